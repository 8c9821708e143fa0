"""Bounded inboxes between a Zenoh callback thread and a service's own loop.

Zenoh's own RingChannel does not say how many samples it overwrote, and every
service must count what it drops, so the callback only appends to one of these
(never blocking) and the service thread does the decoding and the work.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time


@dataclasses.dataclass(frozen=True, slots=True)
class Received:
    key: str
    payload: bytes
    recv_ns: int  # time.time_ns() when the callback ran


class Inbox:
    """A bounded queue that never blocks the producer.

    ``latest_wins``: a full inbox drops its oldest item (frames, depth: only the
    newest matters). Otherwise it drops the new item, so that what was queued
    keeps its order (small streams whose every message counts; the capacity is
    chosen so that this only happens when the consumer is dead or far behind).
    Either way the drop is counted.
    """

    def __init__(self, capacity: int, *, latest_wins: bool, wake: threading.Event | None = None):
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.capacity = capacity
        self.latest_wins = latest_wins
        self.dropped = 0
        self._items: collections.deque[Received] = collections.deque()
        self._lock = threading.Lock()
        self._wake = wake or threading.Event()

    def push(self, item: Received) -> None:
        with self._lock:
            if len(self._items) >= self.capacity:
                self.dropped += 1
                if not self.latest_wins:
                    return
                self._items.popleft()
            self._items.append(item)
        self._wake.set()

    def pop(self) -> Received | None:
        with self._lock:
            return self._items.popleft() if self._items else None

    def get(self, timeout: float) -> Received | None:
        """The oldest item, waiting up to ``timeout`` s for one."""
        deadline = time.monotonic() + timeout
        while (item := self.pop()) is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._wake.wait(remaining):
                return None
            # The wake may be stale (set for an item already taken); look again.
            self._wake.clear()
        return item

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
