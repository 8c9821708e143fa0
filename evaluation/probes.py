"""Watching the pipeline from outside, as an operator would: the observer's ``/pose`` every 50 ms.

:class:`PoseProbe` keeps every answer with its time. Run as ``python -m evaluation.probes URL OUT``
it writes them to OUT as JSON lines, with ``/health`` once a second, until SIGINT/SIGTERM: the
two-host drill runs it inside the cart host's network namespace, where the REST port is.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from collections.abc import Callable

PROBE_EVERY_S = 0.05
HEALTH_EVERY_S = 1.0


@dataclasses.dataclass
class Probe:
    t: float  # time.monotonic(): one clock for every process on the machine, namespaces included
    code: int  # HTTP status, 0 when nothing answered
    status: str | None = None
    seq: int | None = None
    age_ms: float | None = None


class PoseProbe:
    """``GET /pose`` every ``PROBE_EVERY_S`` in a thread (and ``/health`` every ``HEALTH_EVERY_S``)."""

    def __init__(self, base_url: str, sink: Callable[[dict], None] | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.probes: list[Probe] = []
        self.health: dict | None = None
        self._sink = sink
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        import httpx

        next_health = 0.0
        from shared.api_token import auth_headers

        with httpx.Client(timeout=1.0, headers=auth_headers()) as client:
            while not self._stop.wait(PROBE_EVERY_S):
                t = time.monotonic()
                try:
                    reply = client.get(f"{self.base_url}/pose")
                    body = reply.json() if reply.status_code == 200 else {}
                    probe = Probe(
                        t, reply.status_code, body.get("status"), body.get("seq"), body.get("age_ms")
                    )
                except (httpx.HTTPError, ValueError):
                    probe = Probe(t, 0)
                self.probes.append(probe)
                if self._sink:
                    self._sink({"pose": dataclasses.asdict(probe)})
                if t >= next_health:
                    next_health = t + HEALTH_EVERY_S
                    try:
                        self.health = client.get(f"{self.base_url}/health", timeout=3.0).json()
                    except (httpx.HTTPError, ValueError):
                        continue
                    if self._sink:
                        self._sink({"health": self.health, "t": t})

    def since(self, t: float) -> list[Probe]:
        return [p for p in list(self.probes) if p.t >= t]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def poll_until(predicate, timeout_s: float, every_s: float = 0.05):
    """``predicate()``'s first truthy value within ``timeout_s``, else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    return None


def steady_ok(probes: list[Probe], after: float, newer_than: int | None, n: int = 3) -> float | None:
    """When ``n`` answers in a row after ``after`` were ``ok`` on a seq other than ``newer_than``."""
    run: list[Probe] = []
    for p in probes:
        if p.t < after:
            continue
        fresh = p.code == 200 and p.status == "ok" and (newer_than is None or p.seq != newer_than)
        run = [*run, p] if fresh else []
        if len(run) >= n:
            return run[0].t
    return None


def read_probe_file(path) -> tuple[list[Probe], list[tuple[float, dict]]]:
    """What ``python -m evaluation.probes`` wrote: the pose answers and the timed health reports."""
    probes, health = [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                row = json.loads(line)
            except ValueError:
                continue  # the last line of a killed probe may be cut
            if "pose" in row:
                probes.append(Probe(**row["pose"]))
            elif "health" in row:
                health.append((row["t"], row["health"]))
    return probes, health


def main(argv: list[str] | None = None) -> int:
    base_url, out = (argv or sys.argv[1:])[:2]
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open(out, "w", encoding="utf-8") as f:
        lock = threading.Lock()

        def sink(row: dict) -> None:
            with lock:
                f.write(json.dumps(row) + "\n")
                f.flush()

        probe = PoseProbe(base_url, sink)
        probe.start()
        stop.wait()
        probe.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
