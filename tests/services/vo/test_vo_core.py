import dataclasses
import threading

from services.vo.core import DEPTH_LAG, VoCore
from services.vo.service import run
from shared.fake_bus import FakeBus
from shared.messages import Stream, TrackingState
from tests.helpers import wait_until


def test_depth_maps_a_few_frames_late_are_used_older_ones_are_not(sim_run):
    core = VoCore()
    core.update_depth(sim_run.depth_message(0))
    assert core._depth_at(0) is not None
    assert core._depth_at(DEPTH_LAG) is not None
    assert core._depth_at(DEPTH_LAG + 1) is None


def test_core_counts_and_the_looming_message_carries_the_cues(sim_run):
    core = VoCore()
    for i, frame in enumerate(sim_run.frames[:20]):
        if i:
            core.update_depth(sim_run.depth_message(i - 1))
        pose, looming = core.update_frame(frame)
        assert pose.seq == frame.seq and pose.backend == "flow"
        assert (looming is None) == (i == 0)
    assert core.counters.frames == 20 and core.counters.with_depth == 19
    assert looming.speed_mm_s is not None and looming.valid
    assert pose.state is TrackingState.TRACKING


def test_a_new_camera_matrix_restarts_the_vo(sim_run):
    core = VoCore()
    for frame in sim_run.frames[:15]:
        core.update_frame(frame)
    frame = sim_run.frames[15]
    K = frame.K.copy()
    K[0, 0] *= 1.1
    pose, looming = core.update_frame(dataclasses.replace(frame, K=K))
    assert pose.state is TrackingState.INITIALIZING and looming is None


def test_the_service_publishes_vo_and_looming_and_drops_bad_input(sim_run):
    bus = FakeBus("vo")
    stop = threading.Event()
    thread = threading.Thread(target=run, args=(bus, VoCore(), stop))
    thread.start()
    try:
        assert wait_until(lambda: len(bus._subscribers) >= 2)
        bus.inject(bus.keys.stream(Stream.FRAME), b"\x93garbage")
        bus.inject(bus.keys.stream(Stream.DEPTH), b"junk")
        for i in range(4):
            if i:
                bus.publish(Stream.DEPTH, sim_run.depth_message(i - 1))
            bus.publish(Stream.FRAME, sim_run.frames[i])
            assert wait_until(lambda i=i: len(bus.sent[Stream.VO]) == i + 1)
        assert wait_until(lambda: len(bus.sent[Stream.LOOMING]) == 3)
    finally:
        stop.set()
        thread.join(5)
    assert bus.stats.counters("frame").decode_errors == 1
    assert bus.stats.counters("depth").decode_errors == 1
    assert [m.seq for m in bus.sent_messages(Stream.VO)] == [0, 1, 2, 3]
