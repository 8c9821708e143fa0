import threading

import pytest

from shared.channels import Inbox, Received
from shared.fake_bus import FakeBus
from shared.messages import Frame, FrameEncoding, Stream, TruthPose
from tests.helpers import example


def _item(i: int) -> Received:
    return Received("k", bytes([i]), i)


def test_ring_inbox_keeps_the_newest_and_counts_drops():
    inbox = Inbox(2, latest_wins=True)
    for i in range(5):
        inbox.push(_item(i))
    assert [inbox.pop().payload, inbox.pop().payload] == [b"\x03", b"\x04"]
    assert inbox.dropped == 3 and inbox.pop() is None


def test_fifo_inbox_keeps_order_and_drops_the_new():
    inbox = Inbox(2, latest_wins=False)
    for i in range(4):
        inbox.push(_item(i))
    assert [inbox.pop().payload, inbox.pop().payload] == [b"\x00", b"\x01"]
    assert inbox.dropped == 2


def test_get_waits_for_a_push_from_another_thread():
    inbox = Inbox(4, latest_wins=False)
    threading.Timer(0.05, inbox.push, args=(_item(9),)).start()
    assert inbox.get(5.0).payload == b"\x09"
    assert inbox.get(0.01) is None


def test_fake_bus_counts_bad_messages_and_keeps_going():
    bus = FakeBus("svc")
    inbox = bus.subscribe(Stream.TRUTH)
    truth = example(TruthPose)
    bus.inject(bus.keys.stream(Stream.TRUTH), b"\x00garbage")
    bus.inject(bus.keys.stream(Stream.TRUTH), example(Frame).to_msgpack())  # a Frame on truth
    bus.publish(Stream.TRUTH, truth)
    decoded = [bus.decode(Stream.TRUTH, inbox.pop()) for _ in range(3)]
    assert decoded[:2] == [None, None] and decoded[2] is not None
    counters = bus.snapshot()["streams"]["truth"]
    assert counters["decode_errors"] == 2 and counters["received"] == 1 and counters["published"] == 1
    assert "latency_ms" in counters


def test_a_frame_whose_jpeg_does_not_decode_is_a_counted_bad_message():
    bus = FakeBus("svc")
    inbox = bus.subscribe(Stream.FRAME)
    good = example(Frame, encoding=FrameEncoding.JPEG)
    sof = good.data.find(b"\xff\xc0")
    header_only = good.data[: sof + 2 + int.from_bytes(good.data[sof + 2 : sof + 4], "big")] + b"\xff\xd9"
    bus.publish(Stream.FRAME, Frame(0, 1, good.width, good.height, FrameEncoding.JPEG, header_only, good.K))
    bus.publish(Stream.FRAME, good)
    assert bus.decode_frame(inbox.pop()) is None
    frame = bus.decode_frame(inbox.pop())
    assert frame is not None and frame.image() is frame.image()  # decoded once, kept
    counters = bus.stats.counters("frame")
    assert counters.decode_errors == 1 and counters.received == 1  # the bad one counted once, as bad only


def test_a_jpeg_is_refused_at_decode_when_its_header_disagrees_with_the_frame():
    from shared.messages import jpeg_size

    good = example(Frame, encoding=FrameEncoding.JPEG)
    assert jpeg_size(good.data) == (good.width, good.height)
    with pytest.raises(ValueError, match="JPEG header says 64x48"):
        Frame(0, 1, good.width + 1, good.height, FrameEncoding.JPEG, good.data, good.K)
    with pytest.raises(ValueError, match="not a JPEG"):
        Frame(0, 1, good.width, good.height, FrameEncoding.JPEG, b"\xff\xd8 not a jpeg", good.K)


def test_a_cores_own_counters_are_served_with_the_streams():
    from services.depth.core import JoinCounters

    bus = FakeBus("depth")
    counters = JoinCounters()
    bus.stats.attach("join", counters)
    bus.stats.attach("extra", lambda: {"n": 3})
    counters.duplicates += 2  # live: read at each snapshot
    snapshot = bus.cluster_health()["depth"]["stats"]
    assert snapshot["counters"]["join"]["duplicates"] == 2
    assert snapshot["counters"]["extra"] == {"n": 3}
    assert "counters" not in FakeBus("other").snapshot()


def test_a_core_that_raises_is_counted_logged_and_the_service_goes_on(caplog):
    from shared.fake_bus import FakeBus
    from shared.messages import Stream

    bus = FakeBus("depth")
    for seq in range(3):
        with bus.guard(Stream.FRAME, seq):
            raise ValueError("a case no fuzzer found")
    with bus.guard(Stream.FRAME, 3):
        pass  # a good message afterwards goes through untouched
    assert bus.stats.snapshot()["streams"]["frame"]["update_errors"] == 3
    errors = [r for r in caplog.records if "update failed on frame" in r.getMessage()]
    assert len(errors) == 3 and errors[0].exc_info and not errors[1].exc_info
