import dataclasses
import threading

import numpy as np

from services.vo.core import DEPTH_LAG, VoCore
from services.vo.service import run
from shared.fake_bus import FakeBus
from shared.messages import DepthEncoding, DepthMap, Stream, TrackingState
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


def _frame(sim_run, i, seq=None, stamp_ns=None):
    f = sim_run.frames[i]
    return dataclasses.replace(
        f, seq=f.seq if seq is None else seq, stamp_ns=f.stamp_ns if stamp_ns is None else stamp_ns
    )


def test_a_repeated_frame_is_not_stepped_again(sim_run):
    core = VoCore()
    for i in range(8):
        pose, _ = core.update_frame(sim_run.frames[i])
    again, looming = core.update_frame(sim_run.frames[7])
    assert again is pose and looming is None
    assert core.counters.duplicates == 1 and core.counters.frames == 8


def test_an_older_frame_is_late_not_stepped_and_gets_a_lost_pose(sim_run):
    core = VoCore()
    for i in range(10):
        core.update_frame(sim_run.frames[i])
    pose, looming = core.update_frame(sim_run.frames[4])
    assert pose.seq == sim_run.frames[4].seq and pose.state is TrackingState.LOST and looming is None
    assert core.counters.late == 1 and core.counters.frames == 10
    pose, looming = core.update_frame(sim_run.frames[10])  # and the run goes on
    assert pose.state is TrackingState.TRACKING and looming is not None and looming.valid


def test_one_stray_frame_far_away_costs_nothing_a_restarted_source_one_frame(sim_run):
    core = VoCore()
    for i in range(10):
        core.update_frame(sim_run.frames[i])
    stray, _ = core.update_frame(_frame(sim_run, 3, seq=2**40))  # seq beyond 2**31 (a C int) too
    assert stray.state is TrackingState.LOST
    pose, looming = core.update_frame(sim_run.frames[10])
    assert pose.state is TrackingState.TRACKING and looming is not None
    assert core.counters.stale == 1 and core.counters.restarts == 0
    # The source restarts: seqs from 0 again, stamped later. The first frame is held, the second confirms.
    t0 = sim_run.frames[10].stamp_ns
    first, _ = core.update_frame(_frame(sim_run, 0, seq=0, stamp_ns=t0 + 10**8))
    second, _ = core.update_frame(_frame(sim_run, 1, seq=1, stamp_ns=t0 + 2 * 10**8))
    assert first.state is TrackingState.LOST and core.counters.restarts == 1
    assert second.state is TrackingState.INITIALIZING and np.allclose(second.T_world_cam[:3, 3], 0)


def test_a_stamp_that_does_not_advance_gives_no_looming_cue(sim_run):
    core = VoCore()
    core.update_frame(sim_run.frames[0])
    pose, looming = core.update_frame(_frame(sim_run, 1, stamp_ns=sim_run.frames[0].stamp_ns))
    assert pose.seq == sim_run.frames[1].seq and looming is None
    assert core.counters.stamp_backwards == 1


def test_depth_maps_of_another_size_or_empty_are_not_used(sim_run):
    core = VoCore()
    core.update_frame(sim_run.frames[0])
    h, w = sim_run.depth_mm[0].shape
    for shape in [(0, w), (h // 2, w), (h, 0)]:
        core.update_depth(
            DepthMap.from_mm(np.full(shape, 30.0), seq=0, stamp_ns=0, encoding=DepthEncoding.FLOAT16)
        )
    assert core.counters.depth_size_mismatch == 3
    for i in range(1, 6):  # an empty map at the previous seq once raised IndexError in sample_depth
        core.update_frame(sim_run.frames[i])
    assert core.counters.with_depth == 0


def test_an_estimate_that_is_not_a_rigid_pose_is_not_published(sim_run, monkeypatch):
    core = VoCore()
    for i in range(8):
        good, _ = core.update_frame(sim_run.frames[i])
    real = core._vo.update

    def broken(gray, depth_mm=None):
        estimate = real(gray, depth_mm)
        T = estimate.T_world_cam.copy()
        T[0, 3] = np.nan
        return dataclasses.replace(estimate, T_world_cam=T)

    monkeypatch.setattr(core._vo, "update", broken)
    pose, _ = core.update_frame(sim_run.frames[8])
    assert pose.state is TrackingState.LOST and np.allclose(pose.T_world_cam, good.T_world_cam)
    assert core.counters.invalid == 1


def test_a_tracked_step_faster_than_a_scope_moves_is_a_loss_and_a_new_map(sim_run, monkeypatch):
    core = VoCore()
    for i in range(12):
        core.update_depth(sim_run.depth_message(i))
        good, _ = core.update_frame(sim_run.frames[i])
    assert good.state is TrackingState.TRACKING and core.counters.too_fast == 0  # the scope's own steps
    real = core._vo.update
    dt = (sim_run.frames[12].stamp_ns - sim_run.frames[11].stamp_ns) / 1e9

    def runaway(gray, depth_mm=None, step_mm=1.2 * core.vo_config.max_speed_mm_s * dt):
        estimate = real(gray, depth_mm)
        T = estimate.T_world_cam.copy()
        T[:3, 3] = good.T_world_cam[:3, 3] + [step_mm, 0, 0]
        return dataclasses.replace(estimate, T_world_cam=T)

    monkeypatch.setattr(core._vo, "update", runaway)
    pose, _ = core.update_frame(sim_run.frames[12])
    assert pose.state is TrackingState.LOST and np.allclose(pose.T_world_cam, good.T_world_cam)
    assert core.counters.too_fast == 1 and core.counters.invalid == 0
    assert not core._vo.tracking  # the next frames start a new map, at the last good pose


def test_a_start_pose_no_tip_can_have_is_refused(sim_run):
    core = VoCore()
    far = np.eye(4)
    far[:3, 3] = [1e300, 0, 0]
    core.start_from(far)
    not_rigid = np.eye(4) * 2
    core.start_from(not_rigid)
    assert core.counters.invalid == 2
    pose, _ = core.update_frame(sim_run.frames[0])
    assert np.allclose(pose.T_world_cam[:3, 3], 0)  # at the origin, as on a cold start


def test_the_looming_cue_reuses_the_flow_vos_tracks_and_still_tracks_the_speed(sim_run, monkeypatch):
    from scipy.stats import pearsonr

    from evaluation.sequences import forward_speed
    from services.vo import looming

    own_tracking = []
    real = looming.track_klt
    monkeypatch.setattr(looming, "track_klt", lambda *a: own_tracking.append(1) or real(*a))
    core = VoCore()
    speeds = []
    for i, frame in enumerate(sim_run.frames):
        if i:
            core.update_depth(sim_run.depth_message(i - 1))
        pose, cue = core.update_frame(frame)
        if cue is not None:
            speeds.append(cue.speed_mm_s)
    # The looming tracks features of its own only where the VO had too few tracks to lend it.
    assert core.counters.losses == 0 and own_tracking == []
    true = forward_speed(sim_run.t_s, sim_run.T_world_cam)[1:]
    ok = np.array([s is not None for s in speeds])
    assert ok.mean() > 0.9
    assert pearsonr(true[ok], np.array(speeds, dtype=object)[ok].astype(float))[0] > 0.5
