"""The stream table: every stream's producer, consumers, QoS and message type, in one place.

In the manner of a dataflow manifest. The launcher's start order, the observer's inputs and
displays, the recorder's schemas and the bus's QoS are all read from it, so a new stream or a
new consumer is one edit here.
"""

from __future__ import annotations

import dataclasses
import graphlib

from shared.messages import MESSAGE_TYPES, Message, Stream

SERVICES = ("source", "detector", "depth", "vo", "observer", "recorder")


@dataclasses.dataclass(frozen=True, kw_only=True)
class StreamQos:
    """How a stream is published and how deep a subscriber's inbox is."""

    drop_when_congested: bool  # the publisher drops instead of blocking on a congested link
    priority: str  # name of a zenoh.Priority member
    express: bool  # sent at once, without batching
    latest_wins: bool  # a full inbox overwrites its oldest message instead of refusing the newest
    inbox: int  # a subscriber's inbox depth


# Frames and depth are large and only the newest one is worth processing: a publisher drops
# instead of blocking when the network is congested, and subscribers keep a short ring that
# overwrites the oldest.
BULK = StreamQos(drop_when_congested=True, priority="DATA", express=False, latest_wins=True, inbox=2)
# The measurement streams are small and every message is joined by seq downstream, so they block
# briefly rather than drop and queue deeper.
MEASUREMENT = StreamQos(
    drop_when_congested=False, priority="DATA_HIGH", express=True, latest_wins=False, inbox=64
)
# State is small and urgent: the highest data priority and express (no batching delay), so the
# observer's output overtakes bulk traffic on a shared link.
URGENT = StreamQos(
    drop_when_congested=False, priority="INTERACTIVE_HIGH", express=True, latest_wins=False, inbox=64
)
# Truth only feeds evaluation, so it yields to everything else but is never dropped.
EVALUATION = StreamQos(
    drop_when_congested=False, priority="DATA_LOW", express=False, latest_wins=False, inbox=256
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class StreamSpec:
    """One stream of the dataflow."""

    stream: Stream
    producer: str
    consumers: tuple[str, ...]  # services whose work needs it: they start after the producer
    displayed_by: tuple[str, ...] = ()  # services that only show it (the observer's live views)
    queried_by: tuple[str, ...] = ()  # services that ask for its latest message, once
    qos: StreamQos

    @property
    def message(self) -> type[Message]:
        return MESSAGE_TYPES[self.stream]


STREAM_TABLE: tuple[StreamSpec, ...] = (
    StreamSpec(
        stream=Stream.FRAME,
        producer="source",
        consumers=("detector", "depth", "vo", "recorder"),
        displayed_by=("observer",),
        qos=BULK,
    ),
    StreamSpec(
        stream=Stream.TRUTH,
        producer="source",
        consumers=("recorder",),
        displayed_by=("observer",),
        qos=EVALUATION,
    ),
    StreamSpec(
        stream=Stream.LUMENS,
        producer="detector",
        consumers=("depth", "recorder"),
        displayed_by=("observer",),
        qos=MEASUREMENT,
    ),
    StreamSpec(stream=Stream.DEPTH, producer="depth", consumers=("vo", "recorder"), qos=BULK),
    StreamSpec(stream=Stream.VO, producer="vo", consumers=("observer", "recorder"), qos=MEASUREMENT),
    StreamSpec(
        stream=Stream.HEADING,
        producer="depth",
        consumers=("observer", "recorder"),
        qos=MEASUREMENT,
    ),
    StreamSpec(stream=Stream.LOOMING, producer="vo", consumers=("observer", "recorder"), qos=MEASUREMENT),
    # The VO resumes from the last fused pose after a restart: a query, not a dependency.
    StreamSpec(
        stream=Stream.STATE, producer="observer", consumers=("recorder",), queried_by=("vo",), qos=URGENT
    ),
)

STREAMS: dict[Stream, StreamSpec] = {spec.stream: spec for spec in STREAM_TABLE}
QOS: dict[Stream, StreamQos] = {spec.stream: spec.qos for spec in STREAM_TABLE}


def inputs_of(service: str) -> tuple[Stream, ...]:
    """The streams a service's work consumes, in table order."""
    return tuple(spec.stream for spec in STREAM_TABLE if service in spec.consumers)


def displays_of(service: str) -> tuple[Stream, ...]:
    """Every stream a service may show: what it consumes, displays or produces itself."""
    return tuple(
        spec.stream
        for spec in STREAM_TABLE
        if service in spec.consumers or service in spec.displayed_by or spec.producer == service
    )


def start_order() -> tuple[str, ...]:
    """The services, each after every producer of what it consumes, so that subscribers are up
    before their publishers' first message; ties keep SERVICES' order."""
    sorter = graphlib.TopologicalSorter({name: set() for name in SERVICES})
    for spec in STREAM_TABLE:
        for consumer in spec.consumers:
            sorter.add(consumer, spec.producer)
    sorter.prepare()
    order: list[str] = []
    while sorter.is_active():
        ready = sorted(sorter.get_ready(), key=SERVICES.index)
        order.extend(ready)
        sorter.done(*ready)
    return tuple(order)
