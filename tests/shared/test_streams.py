"""The stream table and what is derived from it: start order, the observer's inputs and displays, QoS."""

import dataclasses
import importlib
import threading
from types import SimpleNamespace

import pytest
import zenoh

from services.observer import join
from services.observer.foxglove_live import FoxgloveLive
from services.observer.live import LiveFeed
from services.observer.service import INPUT_STREAMS
from shared import streams
from shared.bus import publisher_options
from shared.fake_bus import FakeBus
from shared.launcher import PIPELINE_ORDER
from shared.messages import MESSAGE_TYPES, Stream
from shared.streams import QOS, SERVICES, STREAM_TABLE, STREAMS, StreamSpec


def test_every_stream_has_one_entry_with_its_message_type():
    assert [spec.stream for spec in STREAM_TABLE].count(Stream.FRAME) == 1
    assert set(STREAMS) == set(Stream) and len(STREAM_TABLE) == len(Stream)
    for spec in STREAM_TABLE:
        assert spec.message is MESSAGE_TYPES[spec.stream]
        assert spec.producer in SERVICES
        assert set(spec.consumers + spec.displayed_by + spec.queried_by) <= set(SERVICES)
        assert spec.producer not in spec.consumers


def test_the_recorder_consumes_every_stream():
    assert streams.inputs_of("recorder") == tuple(spec.stream for spec in STREAM_TABLE)


def test_the_start_order_puts_every_producer_before_its_consumers():
    assert sorted(PIPELINE_ORDER) == sorted(SERVICES)
    for spec in STREAM_TABLE:
        for consumer in spec.consumers:
            assert PIPELINE_ORDER.index(spec.producer) < PIPELINE_ORDER.index(consumer), spec.stream
    assert PIPELINE_ORDER == ("source", "detector", "depth", "vo", "observer", "recorder")


def test_a_cycle_in_the_table_is_refused(monkeypatch):
    loop = StreamSpec(stream=Stream.VO, producer="observer", consumers=("vo",), qos=streams.MEASUREMENT)
    monkeypatch.setattr(streams, "STREAM_TABLE", (*STREAM_TABLE, loop))
    with pytest.raises(streams.graphlib.CycleError):
        streams.start_order()


def test_the_observer_estimates_from_its_inputs_and_shows_only_what_the_table_gives_it():
    # The join takes exactly the table's inputs, message type by message type.
    assert {MESSAGE_TYPES[s].__name__ for s in INPUT_STREAMS} == {c.__name__ for c in join._FIELD}
    assert [join._FIELD[MESSAGE_TYPES[s]] for s in INPUT_STREAMS] == list(join.INPUTS)
    shown = set(streams.displays_of("observer"))
    for viewer in (LiveFeed, FoxgloveLive):
        assert set(viewer.STREAMS) <= shown, viewer


def test_qos_comes_from_the_table_and_keeps_its_meaning():
    assert QOS[Stream.FRAME].drop_when_congested and QOS[Stream.FRAME].latest_wins
    assert not QOS[Stream.STATE].drop_when_congested and QOS[Stream.STATE].express
    assert (
        publisher_options(Stream.FRAME, lossless=True)["congestion_control"] == zenoh.CongestionControl.BLOCK
    )
    assert publisher_options(Stream.FRAME)["congestion_control"] == zenoh.CongestionControl.DROP
    with pytest.raises(TypeError):
        streams.StreamQos(True, "DATA", False, True, 2)  # keyword fields only
    assert all(dataclasses.is_dataclass(q) for q in QOS.values())


@pytest.mark.parametrize("service", ["detector", "depth", "vo"])
def test_each_perception_service_subscribes_to_what_the_table_says_it_consumes(service):
    """The adapters name their subscriptions; this holds them to the table (a stub core: the loop
    is stopped before it steps)."""
    run = importlib.import_module(f"services.{service}.service").run
    bus, stop = FakeBus(service), threading.Event()
    stop.set()
    run(bus, SimpleNamespace(counters={}, loop_config=None), stop)
    assert set(bus.subscribed) == set(streams.inputs_of(service))
