"""An in-memory bus with the surface of :class:`shared.bus.ZenohBus`, for unit tests.

Publishing encodes to msgpack and subscribers decode it again, so a unit test
exercises the same wire format as production; nothing leaves the process.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator

from shared.bus import Bus
from shared.channels import Inbox, Received
from shared.keys import KeySpace
from shared.messages import Message, Stream


class FakeBus(Bus):
    def __init__(self, service: str = "test", keys: KeySpace | None = None) -> None:
        super().__init__(keys or KeySpace(), service)
        self.sent: dict[Stream, list[bytes]] = defaultdict(list)
        self._subscribers: dict[str, list[Inbox]] = defaultdict(list)
        self.subscribed: list[Stream] = []  # in the order the service subscribed

    def publish_bytes(self, stream: Stream, payload: bytes) -> None:
        self.sent[stream].append(payload)
        self.stats.published(stream.value)
        self.inject(self.keys.stream(stream), payload)

    def inject(self, key: str, payload: bytes) -> None:
        """Deliver a payload as if it arrived from the network on ``key``."""
        item = Received(key, payload, time.time_ns())
        for inbox in self._subscribers[key] + self._subscribers["**"]:
            inbox.push(item)

    def subscribe(self, stream: Stream, capacity: int | None = None) -> Inbox:
        inbox = self._stream_inbox(stream, capacity)
        self._subscribers[self.keys.stream(stream)].append(inbox)
        self.subscribed.append(stream)
        return inbox

    def subscribe_everything(self, capacity: int) -> Inbox:
        inbox = self._inbox("**", capacity, latest_wins=False)
        self._subscribers["**"].append(inbox)
        return inbox

    def announce(self) -> None:
        self.announced = True

    def make_lossless(self, stream: Stream) -> None:
        self.lossless = getattr(self, "lossless", set()) | {stream}

    def wait_for(self, services: tuple[str, ...], timeout: float, stop: threading.Event) -> list[str]:
        return []

    def prepare(self, streams: tuple[Stream, ...]) -> None:
        pass

    def cluster_health(self, timeout: float = 0.5) -> dict[str, dict]:
        return {self.service: {"alive": True, "stats": self.snapshot()}}

    def serve_latest(self, stream: Stream, latest: Callable[[], Message | None]) -> None:
        self.latest_providers = getattr(self, "latest_providers", {}) | {stream: latest}

    def _latest_answers(self, stream: Stream, timeout: float) -> Iterator[tuple[str, bytes]]:
        """What a test put in ``latest_providers`` (another service's ``serve_latest``), if anything."""
        provider = getattr(self, "latest_providers", {}).get(stream)
        message = None if provider is None else provider()
        if message is not None:
            yield self.keys.latest(stream), message.to_msgpack()

    def sent_messages(self, stream: Stream) -> list[Message]:
        from shared.messages import decode

        return [decode(stream, p) for p in self.sent[stream]]

    def close(self) -> None:
        self._subscribers.clear()
