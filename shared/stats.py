"""Per-stream counters that every service keeps and serves: received, dropped, errors, latency.

A service's core keeps counters of its own (the depth join's duplicates, the VO's late frames, the
observer's join): ``stats.attach("join", core.counters)`` serves them in the same snapshot, under
``counters``, so that ``/health`` (which gathers every service's snapshot) shows them too.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

LATENCY_WINDOW = 2048
RATE_WINDOW = 64
RATE_IDLE_S = 2.0


@dataclasses.dataclass
class StreamCounters:
    received: int = 0
    published: int = 0
    dropped: int = 0
    decode_errors: int = 0
    update_errors: int = 0  # messages that decoded but made the service's core raise
    latencies_ms: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=LATENCY_WINDOW)
    )
    # monotonic times of the last messages in or out, for a current rate
    recent_s: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=RATE_WINDOW)
    )

    def rate_hz(self, now_s: float) -> float:
        """Messages per second over the recent window; 0 once the stream has been quiet for RATE_IDLE_S."""
        if len(self.recent_s) < 2 or now_s - self.recent_s[-1] > RATE_IDLE_S:
            return 0.0
        span = self.recent_s[-1] - self.recent_s[0]
        return (len(self.recent_s) - 1) / span if span > 0 else 0.0

    def snapshot(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms, dtype=np.float64)
        out: dict[str, Any] = {
            "received": self.received,
            "published": self.published,
            "dropped": self.dropped,
            "decode_errors": self.decode_errors,
            "update_errors": self.update_errors,
            "rate_hz": self.rate_hz(time.monotonic()),
        }
        if lat.size:
            p50, p95, p99 = np.percentile(lat, [50, 95, 99])
            out["latency_ms"] = {"p50": float(p50), "p95": float(p95), "p99": float(p99), "n": int(lat.size)}
        return out


class ServiceStats:
    """Counters of one service, keyed by stream name; thread-safe."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.started_ns = time.time_ns()
        self._streams: dict[str, StreamCounters] = collections.defaultdict(StreamCounters)
        self._attached: dict[str, Any] = {}
        self._lock = threading.Lock()

    def attach(self, name: str, counters: Any | Callable[[], dict]) -> None:
        """Serve a core's own counters under ``counters.<name>``: a dataclass of numbers (read at each
        snapshot, so it stays live), or a callable that returns a dict."""
        with self._lock:
            self._attached[name] = counters

    def received(self, stream: str, stamp_ns: int | None = None, now_ns: int | None = None) -> None:
        with self._lock:
            c = self._streams[stream]
            c.received += 1
            c.recent_s.append(time.monotonic())
            if stamp_ns is not None:
                now_ns = time.time_ns() if now_ns is None else now_ns
                c.latencies_ms.append((now_ns - stamp_ns) / 1e6)

    def published(self, stream: str) -> None:
        with self._lock:
            c = self._streams[stream]
            c.published += 1
            c.recent_s.append(time.monotonic())

    def update_error(self, stream: str) -> int:
        with self._lock:
            c = self._streams[stream]
            c.update_errors += 1
            return c.update_errors

    def decode_error(self, stream: str) -> int:
        with self._lock:
            c = self._streams[stream]
            c.decode_errors += 1
            return c.decode_errors

    def set_dropped(self, stream: str, dropped: int) -> None:
        with self._lock:
            self._streams[stream].dropped = dropped

    def counters(self, stream: str) -> StreamCounters:
        with self._lock:
            return self._streams[stream]

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            out = {
                "service": self.service,
                "uptime_s": (time.time_ns() - self.started_ns) / 1e9,
                "streams": {name: c.snapshot() for name, c in sorted(self._streams.items())},
            }
            attached = dict(self._attached)
        if attached:  # read outside the lock: a callable may take its own
            out["counters"] = {name: _plain(c) for name, c in sorted(attached.items())}
        return out


def _plain(counters: Any) -> dict:
    if dataclasses.is_dataclass(counters) and not isinstance(counters, type):  # an instance, not the class
        return dataclasses.asdict(counters)
    return dict(counters() if callable(counters) else counters)
