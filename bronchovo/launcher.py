"""``bronchovo up``: every chosen service as its own OS process, all Zenoh peers on 127.0.0.1.

Each child listens on its own loopback port and connects to the port of
every child before it (explicit endpoints, multicast scouting off), one link
per pair, so the mesh needs no router and no discovery. The run ends when a finite source finishes, when
``--duration`` has passed, on Ctrl-C, or when every child has exited; the
children are then stopped in pipeline order so the recorder gets the last
messages.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from shared.errors import ConfigError

log = logging.getLogger(__name__)

PIPELINE_ORDER = ("source", "detector", "depth", "vo", "observer", "recorder")
STOP_TIMEOUT_S = 5.0
FINISH_GRACE_S = 1.0  # after a finite source ends, for the others to drain
LOG_TAIL_LINES = 20


@dataclasses.dataclass(frozen=True)
class ServiceCommand:
    name: str
    argv: tuple[str, ...]
    listen: str

    def shell(self) -> str:
        return shlex.join(self.argv)


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def plan(
    source: str,
    only: tuple[str, ...] | None,
    record: str | None,
    *,
    scope: str = "default",
    prefix: str = "bronchovo",
    ports: list[int] | None = None,
    source_args: tuple[str, ...] = (),
    service_args: dict[str, tuple[str, ...]] | None = None,
    python: str = sys.executable,
) -> list[ServiceCommand]:
    """The exact commands ``up`` runs. ``service_args`` adds flags to named services."""
    wanted = only or tuple(s for s in PIPELINE_ORDER if s != "recorder" or record)
    unknown = [s for s in wanted if s not in PIPELINE_ORDER]
    if unknown:
        raise ConfigError(f"--only: unknown services {unknown}; services are {list(PIPELINE_ORDER)}")
    if "recorder" in wanted and not record:
        raise ConfigError("the recorder needs --record FILE")
    names = [s for s in PIPELINE_ORDER if s in wanted]
    ports = ports or free_ports(len(names))
    endpoints = {name: f"tcp/127.0.0.1:{port}" for name, port in zip(names, ports, strict=False)}
    commands = []
    for name in names:
        argv = [
            python,
            "-m",
            f"services.{name}",
            "--mode",
            "peer",
            "--prefix",
            prefix,
            "--scope",
            scope,
            "--listen",
            endpoints[name],
        ]
        # One link per pair: each child dials only the ones started before it. When both ends of a
        # pair dial, Zenoh keeps one of the two links and messages already on the other can be lost
        # (seen: a frame 0 that one subscriber never got).
        for other in names[: names.index(name)]:
            argv += ["--connect", endpoints[other]]
        if name == "source":
            argv += ["--source", source, *source_args]
            others = [n for n in names if n != "source"]
            if others:
                argv += ["--wait-for", ",".join(others)]
        elif name == "recorder":
            argv += ["--out", record]
        argv += (service_args or {}).get(name, ())
        commands.append(ServiceCommand(name, tuple(argv), endpoints[name]))
    return commands


class Child:
    def __init__(self, command: ServiceCommand, log_dir: Path) -> None:
        self.command = command
        self.log_path = log_dir / f"{command.name}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in close()
        self.process = subprocess.Popen(
            command.argv,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.reported = False

    @property
    def name(self) -> str:
        return self.command.name

    def tail(self, n: int = LOG_TAIL_LINES) -> str:
        self._log.flush()
        lines = collections.deque(self.log_path.read_text(errors="replace").splitlines(), maxlen=n)
        return "\n".join(lines)

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s; killing it", self.name, timeout)
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def close(self) -> None:
        self._log.close()


def run(
    commands: list[ServiceCommand],
    duration_s: float | None = None,
    log_dir: str | None = None,
    stop: threading.Event | None = None,
    started: Callable[[dict[str, int]], None] | None = None,
) -> int:
    """Start, supervise and stop the children; 0 if every child ended cleanly.

    ``started`` is called once with each child's pid, for a caller that watches them.
    """
    stop = stop or threading.Event()
    folder = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="bronchovo-up-"))
    folder.mkdir(parents=True, exist_ok=True)
    children = [Child(c, folder) for c in commands]
    log.info("started %s; logs in %s", ", ".join(f"{c.name} (pid {c.process.pid})" for c in children), folder)
    if started is not None:
        started({c.name: c.process.pid for c in children})
    deadline = time.monotonic() + duration_s if duration_s else None
    failed = False
    try:
        while not stop.is_set():
            for child in children:
                code = child.process.poll()
                if code is not None and not child.reported:
                    child.reported = True
                    if code != 0:
                        failed = True
                        log.error(
                            "%s exited with code %d; last lines of %s:\n%s",
                            child.name,
                            code,
                            child.log_path,
                            child.tail(),
                        )
                    else:
                        log.info("%s finished", child.name)
            source = next((c for c in children if c.name == "source"), None)
            if source is not None and source.reported:
                stop.wait(FINISH_GRACE_S)
                break
            if all(c.reported for c in children):
                break
            if deadline is not None and time.monotonic() >= deadline:
                log.info("duration reached")
                break
            stop.wait(0.1)
    finally:
        for child in children:  # pipeline order: producers first, the recorder last
            code = child.stop()
            if code != 0 and not child.reported:
                failed = True
                log.error("%s exited with code %d on stop; last lines:\n%s", child.name, code, child.tail())
            child.close()
    return 1 if failed else 0
