import numpy as np

from services.depth import core as depth_core
from services.depth.core import DepthCore
from services.depth.service import run
from shared.fake_bus import FakeBus
from shared.messages import Frame, LumenTrack, LumenTracks, Stream
from tests.helpers import every_message


def _frame(seq: int) -> Frame:
    frame = every_message()[0]
    return Frame(seq, 1000 + seq, frame.width, frame.height, frame.encoding, frame.data, frame.K)


def _tracks(seq: int, n: int = 1) -> LumenTracks:
    boxes = [LumenTrack(i, np.array([10.0 + 10 * i, 10, 30 + 10 * i, 30]), 0.9, 0) for i in range(n)]
    return LumenTracks(seq, 1000 + seq, 64, 48, tuple(boxes))


def _depth(image):
    h, w = image.shape[:2]
    return np.full((h, w), 20.0, np.float32)


def test_heading_joins_lumens_and_depth_of_the_same_seq_in_either_order():
    core = DepthCore(_depth)
    depth, heading = core.update_frame(_frame(1))
    assert depth.seq == 1 and heading is None
    heading = core.update_lumens(_tracks(1, 2))
    assert heading.seq == 1 and heading.valid and len(heading.rays_cam) == 2
    assert core.update_lumens(_tracks(2)) is None  # its depth is not there yet
    _depth_msg, heading = core.update_frame(_frame(2))
    assert heading is not None and heading.seq == 2 and heading.stamp_ns == 1002
    assert core.counters.joined == 2


def test_no_lumens_gives_an_invalid_heading():
    core = DepthCore(_depth)
    core.update_frame(_frame(5))
    heading = core.update_lumens(_tracks(5, 0))
    assert not heading.valid and heading.rays_cam.shape == (0, 3)


def test_unjoinable_entries_are_counted_not_kept_forever():
    core = DepthCore(_depth)
    for seq in range(depth_core.JOIN_WINDOW + 5):
        core.update_frame(_frame(seq))
    assert core.counters.depth_without_lumens == 5
    assert core.update_lumens(_tracks(0)) is None  # too old: its depth was dropped
    assert core.counters.lumens_without_depth == 1


def test_the_service_publishes_depth_and_heading_on_a_fake_bus():
    import threading

    bus = FakeBus("depth")
    stop = threading.Event()
    thread = threading.Thread(target=run, args=(bus, DepthCore(_depth), stop))
    thread.start()
    try:
        from tests.helpers import wait_until

        assert wait_until(lambda: bus.stats.counters("frame") is not None and len(bus._subscribers) >= 2)
        bus.publish(Stream.FRAME, _frame(3))
        assert wait_until(lambda: len(bus.sent[Stream.DEPTH]) == 1)
        bus.publish(Stream.LUMENS, _tracks(3))
        assert wait_until(lambda: len(bus.sent[Stream.HEADING]) == 1)
        bus.inject(bus.keys.stream(Stream.LUMENS), b"junk")
        assert wait_until(lambda: bus.stats.counters("lumens").decode_errors == 1)
    finally:
        stop.set()
        thread.join(5)
    assert bus.sent_messages(Stream.HEADING)[0].seq == 3
