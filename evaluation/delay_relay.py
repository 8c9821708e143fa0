"""A TCP relay that adds a fixed one-way delay, for links where ``tc netem`` is not in the kernel.

``python -m evaluation.delay_relay LISTEN_PORT=HOST:PORT ... --delay-ms 20`` listens on 127.0.0.1
at each LISTEN_PORT and forwards every connection to its HOST:PORT. Every chunk read from either
side is written to the other ``delay`` later, in order, so the stream arrives late by the delay
and no slower. SIGUSR1 switches the delay on, SIGUSR2 off (it starts off unless ``--on``): the
two-host drill keeps the relay in the path for the whole run and turns the delay on for its
netem phase. Packet loss is not the relay's: it is dropped below TCP (nftables), so that TCP's
own retransmission is what the pipeline sees, as on a real lossy link.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import signal
import sys
import time


class Delay:
    def __init__(self, seconds: float, on: bool) -> None:
        self.seconds = seconds
        self.on = on

    @property
    def now(self) -> float:
        return self.seconds if self.on else 0.0


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: Delay) -> None:
    pending: collections.deque[tuple[float, bytes]] = collections.deque()
    arrived = asyncio.Event()
    done = False

    async def send() -> None:
        while not (done and not pending):
            if not pending:
                arrived.clear()
                await arrived.wait()
                continue
            due, data = pending[0]
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            pending.popleft()
            writer.write(data)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(65536):
            pending.append((time.monotonic() + delay.now, data))
            arrived.set()
    except (ConnectionError, OSError):
        pass
    finally:
        done = True
        arrived.set()
        with contextlib.suppress(ConnectionError, OSError):
            await sender


async def _serve(listen_port: int, host: str, port: int, delay: Delay) -> asyncio.Server:
    async def on_client(client_reader, client_writer) -> None:
        try:
            upstream_reader, upstream_writer = await asyncio.open_connection(host, port)
        except OSError:
            client_writer.close()
            return
        await asyncio.gather(
            _pump(client_reader, upstream_writer, delay), _pump(upstream_reader, client_writer, delay)
        )

    return await asyncio.start_server(on_client, "127.0.0.1", listen_port)


def parse_route(text: str) -> tuple[int, str, int]:
    listen, _, target = text.partition("=")
    host, _, port = target.rpartition(":")
    if not listen.isdigit() or not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected LISTEN_PORT=HOST:PORT")
    return int(listen), host, int(port)


async def _main(routes, delay: Delay) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGUSR1, lambda: setattr(delay, "on", True))
    loop.add_signal_handler(signal.SIGUSR2, lambda: setattr(delay, "on", False))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    servers = [await _serve(listen, host, port, delay) for listen, host, port in routes]
    print("relaying " + ", ".join(f"127.0.0.1:{r[0]} -> {r[1]}:{r[2]}" for r in routes), flush=True)
    await stop.wait()
    for server in servers:
        server.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.delay_relay", description=__doc__)
    parser.add_argument("routes", nargs="+", type=parse_route, metavar="LISTEN_PORT=HOST:PORT")
    parser.add_argument("--delay-ms", type=float, default=20.0, help="one-way delay while on")
    parser.add_argument("--on", action="store_true", help="start with the delay on")
    args = parser.parse_args(argv)
    asyncio.run(_main(args.routes, Delay(args.delay_ms / 1000.0, args.on)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
