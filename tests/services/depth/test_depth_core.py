import numpy as np

from services.depth import core as depth_core
from services.depth.core import DepthCore
from services.depth.service import run
from shared.fake_bus import FakeBus
from shared.messages import Frame, LumenTrack, LumenTracks, Stream
from tests.helpers import example


def _frame(seq: int) -> Frame:
    frame = example(Frame)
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


def test_the_heading_names_its_lead_lumen_the_one_nearest_the_optical_axis():
    core = DepthCore(_depth)
    core.update_frame(_frame(3))
    heading = core.update_lumens(_tracks(3, 3))  # tracks 0-2, box centres at x 20, 30, 40
    assert heading.lead_track_id == 1  # nearest the principal point, x 31.5
    assert heading.lead_track_id in heading.track_ids


def test_no_lumens_gives_an_invalid_heading():
    core = DepthCore(_depth)
    core.update_frame(_frame(5))
    heading = core.update_lumens(_tracks(5, 0))
    assert not heading.valid and heading.rays_cam.shape == (0, 3)
    assert heading.lead_track_id is None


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


def _frame_at(seq: int, stamp_ns: int, K=None) -> Frame:
    frame = _frame(seq)
    frame = Frame(seq, stamp_ns, frame.width, frame.height, frame.encoding, frame.data, frame.K)
    if K is not None:  # past the message's own checks: the core must not rely on them alone
        object.__setattr__(frame, "K", K)
    return frame


def _tracks_at(seq: int, stamp_ns: int, width: int = 64, height: int = 48) -> LumenTracks:
    return LumenTracks(seq, stamp_ns, width, height, (LumenTrack(0, np.array([10.0, 10, 30, 30]), 0.9, 0),))


def test_a_repeated_frame_or_lumens_never_joins_twice():
    core = DepthCore(_depth)
    core.update_frame(_frame(1))
    assert core.update_lumens(_tracks(1)) is not None
    assert core.update_lumens(_tracks(1)) is None  # the same lumens again
    depth, heading = core.update_frame(_frame(1))  # the same frame again: its depth, no heading
    assert depth.seq == 1 and heading is None
    assert core.update_lumens(_tracks(1)) is None
    assert core.counters.joined == 1 and core.counters.duplicates == 3
    core.update_lumens(_tracks(2))
    core.update_lumens(_tracks(2))  # waiting twice: the first copy waits
    _, heading = core.update_frame(_frame(2))
    assert heading is not None and core.counters.duplicates == 4 and core.counters.joined == 2


def test_one_stray_frame_far_ahead_does_not_turn_away_the_lumens_that_wait_for_their_depth():
    core = DepthCore(_depth)
    core.update_frame(_frame(2**63 - 1))  # once made every later lumens look "older than any depth"
    for seq in range(5):
        assert core.update_lumens(_tracks(seq)) is None  # the detector is ahead of the depth network
        _, heading = core.update_frame(_frame(seq))
        assert heading is not None and heading.seq == seq


def test_a_restarted_source_never_joins_its_frames_with_the_last_runs_lumens():
    core = DepthCore(_depth)
    core.update_lumens(_tracks_at(3, stamp_ns=1000))  # run A's lumens of seq 3; its depth never came
    _, heading = core.update_frame(_frame_at(3, stamp_ns=9000))  # run B's frame 3
    assert heading is None
    heading = core.update_lumens(_tracks_at(3, stamp_ns=9000))
    assert heading is not None and heading.stamp_ns == 9000


def test_lumens_of_another_image_size_give_an_invalid_heading():
    core = DepthCore(_depth)
    core.update_frame(_frame(4))
    heading = core.update_lumens(LumenTracks(4, 1004, 640, 480, _tracks(4).tracks))
    assert heading is not None and not heading.valid and core.counters.size_mismatch == 1


def test_rays_that_are_not_finite_give_an_invalid_heading_not_an_exception():
    K = np.diag([5e-324, 5e-324, 1.0])  # K^-1 overflows (decode refuses such a K now, too)
    core = DepthCore(_depth)
    core.update_frame(_frame_at(6, 1006, K=K))
    heading = core.update_lumens(_tracks_at(6, 1006))
    assert heading is not None and not heading.valid and core.counters.invalid == 1


def test_a_depth_estimate_that_is_not_finite_is_published_with_no_depth_there():
    def estimate(image):
        depth = _depth(image)
        depth[0, 0] = np.nan
        return depth

    depth, _ = DepthCore(estimate).update_frame(_frame(7))
    assert np.isfinite(depth.depth_mm()).all() and depth.depth_mm()[0, 0] == 0
