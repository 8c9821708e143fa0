"""The bus a service talks to: publish and subscribe by stream, with QoS, counters and liveliness.

:class:`ZenohBus` is the real one; :class:`shared.fake_bus.FakeBus` has the same
surface in memory for unit tests. A service's adapter code is written against
this surface only: receive, decode, update, encode, put.
"""

from __future__ import annotations

import abc
import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Literal, overload

from shared.channels import Inbox, Received
from shared.errors import MessageError
from shared.keys import KeySpace
from shared.messages import (
    DepthMap,
    Frame,
    FusedState,
    Heading,
    Looming,
    LumenTracks,
    Message,
    Stream,
    TruthPose,
    VoPose,
    decode,
)
from shared.stats import ServiceStats
from shared.streams import QOS

if TYPE_CHECKING:  # zenoh is imported where a session is made, not by every bus user
    import zenoh

log = logging.getLogger(__name__)

# How many decode errors per stream are logged one by one before the log only
# reports every LOG_EVERY-th: a hostile publisher must not flood the log.
LOG_FIRST = 10
LOG_EVERY = 1000


def publisher_options(stream: Stream, lossless: bool = False) -> dict:
    """The zenoh ``declare_publisher`` keyword arguments for a stream's QoS."""
    import zenoh

    qos = QOS[stream]
    drop = qos.drop_when_congested and not lossless
    return {
        "congestion_control": zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK,
        "priority": getattr(zenoh.Priority, qos.priority),
        "express": qos.express,
    }


def alive_services(session: zenoh.Session, keys: KeySpace, timeout: float = 1.0) -> set[str]:
    """The services of a scope whose liveliness token a zenoh session sees."""
    replies = session.liveliness().get(keys.alive_all(), timeout=timeout)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def wait_alive(
    session: zenoh.Session,
    keys: KeySpace,
    services: Iterable[str],
    timeout: float,
    stop: threading.Event | None = None,
) -> list[str]:
    """Wait until every named service is alive; the ones still missing at the timeout (or the stop)."""
    stop = stop or threading.Event()
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        missing = sorted(set(services) - alive_services(session, keys, min(1.0, max(0.2, remaining))))
        if not missing or stop.is_set() or time.monotonic() >= deadline:
            return missing
        stop.wait(0.05)


class Bus(abc.ABC):
    """What a service's adapter talks to: :class:`ZenohBus`, or :class:`shared.fake_bus.FakeBus` in
    unit tests. Decoding, counting and the update guard are shared; transport is each one's own.

    ``decode`` is typed per stream, so a ``bus.decode(Stream.FRAME, item)`` is a ``Frame``.
    """

    def __init__(self, keys: KeySpace, service: str) -> None:
        self.keys = keys
        self.service = service
        self.stats = ServiceStats(service)
        self._wake = threading.Event()
        self._inboxes: dict[str, Inbox] = {}

    def _inbox(self, name: str, capacity: int, latest_wins: bool) -> Inbox:
        inbox = Inbox(capacity, latest_wins=latest_wins, wake=self._wake)
        self._inboxes[name] = inbox
        return inbox

    def _stream_inbox(self, stream: Stream, capacity: int | None) -> Inbox:
        """A stream's inbox, as deep as its QoS says unless ``capacity`` is given."""
        qos = QOS[stream]
        return self._inbox(stream.value, capacity or qos.inbox, qos.latest_wins)

    def wait(self, timeout: float) -> bool:
        """Wait until any inbox of this bus may have something; True if woken."""
        woken = self._wake.wait(timeout)
        self._wake.clear()
        return woken

    @overload
    def decode(self, stream: Literal[Stream.FRAME], item: Received) -> Frame | None: ...
    @overload
    def decode(self, stream: Literal[Stream.LUMENS], item: Received) -> LumenTracks | None: ...
    @overload
    def decode(self, stream: Literal[Stream.DEPTH], item: Received) -> DepthMap | None: ...
    @overload
    def decode(self, stream: Literal[Stream.HEADING], item: Received) -> Heading | None: ...
    @overload
    def decode(self, stream: Literal[Stream.VO], item: Received) -> VoPose | None: ...
    @overload
    def decode(self, stream: Literal[Stream.LOOMING], item: Received) -> Looming | None: ...
    @overload
    def decode(self, stream: Literal[Stream.STATE], item: Received) -> FusedState | None: ...
    @overload
    def decode(self, stream: Literal[Stream.TRUTH], item: Received) -> TruthPose | None: ...
    @overload
    def decode(self, stream: Stream, item: Received) -> Message | None: ...
    def decode(self, stream: Stream, item: Received) -> Message | None:
        """Decode one received payload; a bad one is counted, logged and dropped (None)."""
        message = self._decode(stream, item)
        if message is not None:
            self.stats.received(stream.value, message.stamp_ns, item.recv_ns)
        return message

    def decode_frame(self, item: Received) -> Frame | None:
        """Decode a frame and its image; a JPEG that does not decode counts as a bad message (only)."""
        frame = self._decode(Stream.FRAME, item)
        if not isinstance(frame, Frame):
            return None
        try:
            frame.image()
        except MessageError as exc:
            self._dropped(Stream.FRAME, item, exc)
            return None
        self.stats.received(Stream.FRAME.value, frame.stamp_ns, item.recv_ns)
        return frame

    def _decode(self, stream: Stream, item: Received) -> Message | None:
        try:
            return decode(stream, item.payload)
        except MessageError as exc:
            self._dropped(stream, item, exc)
            return None

    def _dropped(self, stream: Stream, item: Received, exc: MessageError) -> None:
        """Count a bad message once (decode_errors of its stream) and log it, rate-limited per stream."""
        n = self.stats.decode_error(stream.value)
        if n <= LOG_FIRST or n % LOG_EVERY == 0:
            log.warning("%s: dropped bad message #%d on %s: %s", self.service, n, item.key, exc)

    @contextlib.contextmanager
    def guard(self, stream: Stream, seq: int) -> Iterator[None]:
        """Run a core's update on one decoded message; if it raises, count it (``update_errors``),
        log it (rate-limited, with the trace the first time) and go on: the fuzzer's fixes keep the
        cores from raising, and this keeps a service up for what no fuzzer found."""
        try:
            yield
        except Exception as exc:
            n = self.stats.update_error(stream.value)
            if n <= LOG_FIRST or n % LOG_EVERY == 0:
                log.error("%s: update failed on %s %d (#%d): %s", self.service, stream.value, seq, n, exc,
                          exc_info=n == 1)  # fmt: skip

    def sync_dropped(self) -> None:
        for name, inbox in self._inboxes.items():
            self.stats.set_dropped(name, inbox.dropped)

    def snapshot(self) -> dict:
        self.sync_dropped()
        return self.stats.snapshot()

    def publish(self, stream: Stream, message: Message) -> None:
        self.publish_bytes(stream, message.to_msgpack())

    @abc.abstractmethod
    def publish_bytes(self, stream: Stream, payload: bytes) -> None: ...

    @abc.abstractmethod
    def subscribe(self, stream: Stream, capacity: int | None = None) -> Inbox:
        """An inbox of the stream's messages, as deep as its QoS says unless ``capacity`` is given."""

    @abc.abstractmethod
    def subscribe_everything(self, capacity: int) -> Inbox:
        """Every data key of the scope, in arrival order (the recorder)."""

    @abc.abstractmethod
    def announce(self) -> None:
        """Declare this service alive, once its subscribers are declared."""

    @abc.abstractmethod
    def make_lossless(self, stream: Stream) -> None:
        """Publish ``stream`` with blocking congestion control, whatever its QoS says."""

    @abc.abstractmethod
    def prepare(self, streams: tuple[Stream, ...]) -> None:
        """Declare these streams' publishers now, so routes to subscribers exist by the first put."""

    @abc.abstractmethod
    def wait_for(self, services: tuple[str, ...], timeout: float, stop: threading.Event) -> list[str]:
        """Wait until every named service is alive; the ones still missing at the timeout."""

    @abc.abstractmethod
    def serve_latest(self, stream: Stream, latest: Callable[[], Message | None]) -> None:
        """Answer queries for the stream's newest message with ``latest()``."""

    @overload
    def query_latest(self, stream: Literal[Stream.STATE], timeout: float = 1.0) -> FusedState | None: ...
    @overload
    def query_latest(self, stream: Stream, timeout: float = 1.0) -> Message | None: ...
    def query_latest(self, stream: Stream, timeout: float = 1.0) -> Message | None:
        """Whoever serves the stream's latest message, asked for it; None if nobody has one.

        The answer goes through the wire format, and a bad one is counted and dropped like any.
        """
        for key, payload in self._latest_answers(stream, timeout):
            message = self._decode(stream, Received(key, payload, time.time_ns()))
            if message is not None:
                return message
        return None

    @abc.abstractmethod
    def _latest_answers(self, stream: Stream, timeout: float) -> Iterator[tuple[str, bytes]]:
        """(key, payload) of each answer to a latest-message query."""

    @abc.abstractmethod
    def cluster_health(self, timeout: float = 0.5) -> dict[str, dict]:
        """Every service of the scope: alive and its counters."""


class ZenohBus(Bus):
    """The bus over a zenoh.Session. Declares the service's liveliness token and stats queryable."""

    def __init__(self, session: zenoh.Session, keys: KeySpace, service: str) -> None:
        super().__init__(keys, service)
        self.session = session
        self._publishers: dict[Stream, zenoh.Publisher] = {}
        self._lossless: set[Stream] = set()
        self._declared: list[zenoh.Queryable | zenoh.Subscriber | zenoh.LivelinessToken] = [
            session.declare_queryable(keys.stats(service), self._on_stats_query)
        ]

    def announce(self) -> None:
        """Declare this service alive. Call it once its subscribers are declared, so that
        whoever waits for the token (a source, a test) knows they will receive."""
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(self.service)))

    def alive_services(self) -> set[str]:
        return alive_services(self.session, self.keys)

    def wait_for(self, services: tuple[str, ...], timeout: float, stop: threading.Event) -> list[str]:
        """Wait until every named service is alive; the ones still missing at the timeout."""
        return wait_alive(self.session, self.keys, services, timeout, stop)

    def serve_latest(self, stream: Stream, latest: Callable[[], Message | None]) -> None:
        """Answer queries on ``keys.latest(stream)`` with ``latest()``, for clients that ask, not subscribe.

        Before there is anything to answer, the reply is an error saying so.
        """
        key = self.keys.latest(stream)

        def on_query(query: zenoh.Query) -> None:
            message = latest()
            if message is None:
                query.reply_err(f"no {stream.value} yet".encode())
            else:
                query.reply(key, message.to_msgpack())

        self._declared.append(self.session.declare_queryable(key, on_query))

    def _latest_answers(self, stream: Stream, timeout: float) -> Iterator[tuple[str, bytes]]:
        for reply in self.session.get(self.keys.latest(stream), timeout=timeout):
            if reply.ok is not None:
                yield str(reply.ok.key_expr), reply.ok.payload.to_bytes()

    def cluster_health(self, timeout: float = 0.5) -> dict[str, dict]:
        """Every service of the scope: alive (its liveliness token) and its counters (its stats query)."""
        alive = self.alive_services()
        stats = {}
        for reply in self.session.get(self.keys.stats("*"), timeout=timeout):
            if reply.ok is None:
                continue
            name = str(reply.ok.key_expr).rsplit("/", 1)[-1]
            try:
                stats[name] = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                stats[name] = {"error": "unreadable stats reply"}
        return {
            name: {"alive": name in alive, "stats": stats.get(name)} for name in sorted(alive | set(stats))
        }

    def _on_stats_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.stats(self.service), json.dumps(self.snapshot()).encode())

    def make_lossless(self, stream: Stream) -> None:
        """Publish ``stream`` with blocking congestion control, whatever its QoS says.

        For a source that runs as fast as the transport takes it (replay at
        ``--rate max``): there, dropping on congestion would lose the frames
        that a paced run never loses. Call it before the first publish.
        """
        if stream in self._publishers:
            raise RuntimeError(f"{stream.value} already has a publisher")
        self._lossless.add(stream)

    def prepare(self, streams: tuple[Stream, ...]) -> None:
        """Declare these streams' publishers now, so routes to subscribers exist by the first put."""
        for stream in streams:
            self._publisher(stream)

    def _publisher(self, stream: Stream) -> zenoh.Publisher:
        publisher = self._publishers.get(stream)
        if publisher is None:
            options = publisher_options(stream, lossless=stream in self._lossless)
            publisher = self.session.declare_publisher(self.keys.stream(stream), **options)
            self._publishers[stream] = publisher
        return publisher

    def publish_bytes(self, stream: Stream, payload: bytes) -> None:
        self._publisher(stream).put(payload)
        self.stats.published(stream.value)

    def _subscribe_key(self, key: str, inbox: Inbox) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            # Runs on a zenoh thread: copy out and hand over, never block here.
            inbox.push(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe(self, stream: Stream, capacity: int | None = None) -> Inbox:
        inbox = self._stream_inbox(stream, capacity)
        self._subscribe_key(self.keys.stream(stream), inbox)
        return inbox

    def subscribe_everything(self, capacity: int) -> Inbox:
        """Every data key of the scope, in arrival order (the recorder)."""
        inbox = self._inbox("**", capacity, latest_wins=False)
        self._subscribe_key(self.keys.everything(), inbox)
        return inbox

    def close(self) -> None:
        for entity in reversed(self._declared + list(self._publishers.values())):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session; nothing to release
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self._publishers.clear()
