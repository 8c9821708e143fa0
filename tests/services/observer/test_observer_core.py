import dataclasses

import numpy as np
import pytest

from services.observer.core import ObserverConfig, ObserverCore
from shared.geometry import angles_from_axis, rot_z
from shared.messages import ObserverStatus, TrackingState
from tests.helpers import OBSERVER_DT_NS, ManualClock, heading_input, looming_input, vo_input


def test_a_frame_is_stepped_once_all_three_inputs_are_in():
    core = ObserverCore(clock=ManualClock())
    assert core.update(vo_input(0)) == []
    assert core.update(heading_input(0)) == []
    (state,) = core.update(looming_input(0))
    assert state.seq == 0 and state.status is ObserverStatus.OK
    assert core.counters.complete == 1


def test_a_missing_input_times_out_and_never_stalls_the_others():
    clock = ManualClock()
    core = ObserverCore(ObserverConfig(join_timeout_s=0.2), clock=clock)
    core.update(vo_input(0))
    core.update(heading_input(0))
    assert core.poll() == []
    clock.now = 0.25
    (state,) = core.poll()
    assert state.seq == 0 and core.counters.timed_out == 1
    assert state.innovations.r_v == 0.0  # no looming, no speed innovation
    # The looming message arrives late: counted and dropped, nothing goes back in time.
    assert core.update(looming_input(0)) == []
    assert core.counters.late == 1


def test_a_complete_newer_frame_flushes_older_incomplete_ones_in_order():
    core = ObserverCore(clock=ManualClock())
    core.update(vo_input(0))
    for m in (vo_input(1), heading_input(1), looming_input(1)):
        out = core.update(m)
    assert [s.seq for s in out] == [0, 1]


def test_the_heading_is_rotated_into_the_world_with_the_vos_orientation():
    # A camera yawed by 30 degrees about world z sees the airway straight ahead: d_world is its axis.
    R_world_cam = rot_z(np.radians(30)) @ np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    core = ObserverCore(clock=ManualClock())
    core.update(vo_input(0, R=R_world_cam))
    core.update(looming_input(0))
    (state,) = core.update(heading_input(0, d_cam=(0, 0, 1)))
    assert np.allclose(state.d_hat, R_world_cam[:, 2], atol=1e-6)
    assert (state.phi, state.theta) == pytest.approx(angles_from_axis(R_world_cam[:, 2]))


def test_without_vo_tracking_there_is_no_position_measurement():
    core = ObserverCore(clock=ManualClock())
    core.update(vo_input(0, p=(50.0, 0, 0), state=TrackingState.LOST))
    core.update(looming_input(0))
    (state,) = core.update(heading_input(0))
    assert np.allclose(state.innovations.e_p, 0.0)  # p_m absent: skipped
    assert np.allclose(state.p_hat, 0.0, atol=1.0)


def test_status_goes_degraded_then_lost_as_inputs_go_stale():
    clock = ManualClock()
    core = ObserverCore(clock=clock)
    assert core.status_at(0.0) is ObserverStatus.INITIALIZING
    states = []
    for seq in range(40):
        clock.now = seq * 0.1
        messages = [heading_input(seq), looming_input(seq)] if seq < 10 else [looming_input(seq)]
        messages.append(
            vo_input(seq, p=(seq * 0.5, 0, 0)) if seq < 5 else vo_input(seq, state=TrackingState.LOST)
        )
        for m in messages:
            states += core.update(m)
    clock.now = 100.0
    states += core.poll()
    assert [s.seq for s in states] == list(range(40))
    statuses = [s.status for s in states]
    assert statuses[3] is ObserverStatus.OK
    assert statuses[12] is ObserverStatus.DEGRADED  # VO lost since seq 5: > 0.5 s
    assert statuses[-1] is ObserverStatus.LOST  # neither VO nor heading for > 2 s


@pytest.mark.parametrize("cue, expected", [("speed_mm_s", 5.0), ("rho_dot_median", 20.0)])
def test_the_chosen_speed_cue_feeds_the_observer(cue, expected):
    core = ObserverCore(ObserverConfig(speed_cue=cue), clock=ManualClock())
    core.update(vo_input(0))
    core.update(heading_input(0))
    (state,) = core.update(looming_input(0))
    assert state.innovations.r_v == pytest.approx(expected)  # v_hat starts at 0


def test_the_fused_orientation_is_the_vos_and_held_while_the_vo_is_lost():
    # Held, as the VO holds it: its next map starts at that pose, so an orientation turned with
    # d_hat during the loss would snap back when the VO recovers (the RPE rose above the VO's).
    from scipy.spatial.transform import Rotation

    R_vo = Rotation.from_euler("zyx", [20, -10, 35], degrees=True).as_matrix()
    core = ObserverCore(clock=ManualClock())
    states = []
    for seq in range(30):
        states += core.update(vo_input(seq, R=R_vo)) + core.update(looming_input(seq))
        states += core.update(heading_input(seq, d_cam=(0.1, 0.0, 1.0)))
    assert np.allclose(states[-1].R_world_cam, R_vo)
    lost = []
    for seq in range(30, 40):
        lost += core.update(vo_input(seq, state=TrackingState.LOST)) + core.update(looming_input(seq))
        lost += core.update(heading_input(seq, d_cam=(0.3, 0.0, 1.0)))
    assert np.degrees(np.arccos(lost[-1].d_hat @ states[-1].d_hat)) > 5.0  # the fused axis turned
    assert np.allclose(lost[-1].R_world_cam, R_vo)  # the camera's orientation did not


def test_seqs_that_begin_again_restart_the_estimate():
    core = ObserverCore(clock=ManualClock())
    for seq in range(100, 200):
        for m in (vo_input(seq, p=(seq * 0.1, 0, 0)), heading_input(seq), looming_input(seq)):
            core.update(m)
    assert core.update(vo_input(150)) == [] and core.counters.duplicates == 1  # seq 150 had its VO: dropped
    assert core.update(vo_input(150, p=(99.0, 0, 0))) == [] and core.counters.duplicates == 2
    out = []
    for m in (vo_input(0), heading_input(0), looming_input(0)):  # a looping source: seq 0 again
        out += core.update(m)
    assert core.counters.restarts == 1 and out[-1].seq == 0
    assert np.linalg.norm(out[-1].p_hat) < 1.0  # started over, not carried from seq 199


def _frame_messages(seq, stamp_ns=None, p=(0.0, 0.0, 0.0)):
    messages = [vo_input(seq, p=p), heading_input(seq), looming_input(seq)]
    if stamp_ns is not None:
        messages = [dataclasses.replace(m, stamp_ns=stamp_ns) for m in messages]
    return messages


def _run(core, messages, clock=None, dt_s=0.0):
    out = []
    for m in messages:
        if clock is not None:
            clock.now += dt_s
        out += core.update(m)
    return out


def test_a_duplicate_never_steps_twice_and_the_first_copy_wins():
    core = ObserverCore(clock=ManualClock())
    core.update(vo_input(0, p=(1.0, 0, 0)))
    core.update(vo_input(0, p=(500.0, 0, 0)))  # a second VO for seq 0 while it waits: dropped
    core.update(heading_input(0))
    (state,) = core.update(looming_input(0))
    assert core.counters.duplicates == 1 and core.counters.stepped == 1
    assert state.p_hat[0] == pytest.approx(1.0, abs=0.1)  # the first copy's position, where it starts
    for m in _frame_messages(0):  # all three again after the step: nothing is stepped
        assert core.update(m) == []
    assert core.counters.duplicates == 4 and core.counters.stepped == 1


def test_an_older_seq_after_a_newer_one_was_stepped_is_late_and_dropped():
    core = ObserverCore(clock=ManualClock())
    _run(core, _frame_messages(5))
    before = core.latest
    assert _run(core, _frame_messages(3)) == []
    assert core.counters.late == 3 and core.counters.stepped == 1 and core.latest is before


def test_one_stray_message_far_behind_or_ahead_neither_restarts_nor_derails_the_run():
    clock = ManualClock()
    core = ObserverCore(clock=clock)
    states = []
    for seq in range(100, 110):
        states += _run(core, _frame_messages(seq, p=(seq - 100.0, 0, 0)))
    assert core.update(vo_input(0)) == []  # a replayed old message: held, not a restart
    assert core.update(heading_input(2**63 - 1)) == []  # a hostile seq far ahead: held
    for seq in range(110, 120):
        clock.now += 0.5
        states += _run(core, _frame_messages(seq, p=(seq - 100.0, 0, 0)))
    assert [s.seq for s in states] == list(range(100, 120))
    assert core.counters.restarts == 0 and core.counters.jumps == 0 and core.counters.stale == 2


def test_a_run_far_ahead_is_confirmed_and_the_estimate_goes_on_there():
    core = ObserverCore(clock=ManualClock())
    for seq in range(10):
        _run(core, _frame_messages(seq, p=(float(seq), 0, 0)))
    out = _run(core, _frame_messages(5000, p=(10.0, 0, 0)))  # the pipeline stalled for a while
    assert [s.seq for s in out] == [5000] and core.counters.jumps == 1 and core.counters.restarts == 0
    assert np.linalg.norm(out[0].p_hat - [10.0, 0, 0]) < 5.0  # not started over


def test_a_short_loop_restarts_by_its_newer_stamps_though_its_seqs_go_back_only_a_little():
    core = ObserverCore(clock=ManualClock())
    for seq in range(30):
        _run(core, _frame_messages(seq, p=(seq * 2.0, 0, 0)))
    # the source looped a 30-frame clip: seq 0 again, but stamped after seq 29
    out = []
    for seq in range(5):
        out += _run(core, _frame_messages(seq, stamp_ns=(30 + seq) * OBSERVER_DT_NS))
    assert core.counters.restarts == 1 and [s.seq for s in out] == [0, 1, 2, 3, 4]
    assert np.linalg.norm(out[-1].p_hat) < 1.0  # started over, not carried from seq 29


def test_a_stamp_in_the_far_future_does_not_freeze_the_estimate():
    core = ObserverCore(clock=ManualClock())
    states = []
    for seq in range(10):
        stamp = 10**18 if seq == 3 else seq * OBSERVER_DT_NS  # one frame stamped 30 years ahead
        states += _run(core, _frame_messages(seq, stamp_ns=stamp, p=(seq * 1.0, 0, 0)))
    assert [s.seq for s in states] == list(range(10))
    assert core.counters.stamp_jumps == 2  # out to the future and back
    assert states[-1].p_hat[0] > states[4].p_hat[0] + 2.0  # still integrating after it
    assert states[-1].status is ObserverStatus.OK


def test_a_stamp_going_backwards_integrates_one_dt_not_nothing():
    core = ObserverCore(clock=ManualClock())
    states = []
    for seq, t in enumerate([0, 1, 2, 3, 1, 2]):  # the source's clock stepped back by 0.2 s
        states += _run(core, _frame_messages(seq, stamp_ns=t * OBSERVER_DT_NS))
    assert core.counters.stamp_jumps == 1 and len(states) == 6


def test_messages_of_one_seq_with_different_stamps_do_not_join():
    core = ObserverCore(clock=ManualClock())
    core.update(vo_input(0))
    core.update(dataclasses.replace(heading_input(0), stamp_ns=123))
    assert core.counters.stamp_mismatch == 1


def test_implausible_measurements_are_invalid_and_the_estimate_stays_finite():
    core = ObserverCore(clock=ManualClock())
    states = []
    for seq in range(6):
        p = (1.7e308 if seq % 2 else -1.7e308, 0.0, 0.0)
        states += _run(
            core,
            [
                vo_input(seq, p=p),
                heading_input(seq),
                looming_input(seq, speed=-1.7e308 if seq % 2 else 1.7e308),
            ],
        )
    assert len(states) == 6 and core.counters.invalid == 12
    assert all(np.isfinite(s.p_hat).all() and np.isfinite(s.v_hat) for s in states)


def test_an_estimate_that_stops_being_finite_starts_afresh_without_killing_the_service(monkeypatch):
    core = ObserverCore(clock=ManualClock())
    _run(core, _frame_messages(0))
    real = core.observer.update

    def broken(*args, **kwargs):
        state = real(*args, **kwargs)
        return dataclasses.replace(state, p=(float("nan"), 0.0, 0.0))

    monkeypatch.setattr(core.observer, "update", broken)
    assert _run(core, _frame_messages(1)) == []  # nothing published for that step
    assert core.counters.diverged == 1
    (state,) = _run(core, _frame_messages(2))
    assert np.isfinite(state.p_hat).all()


def test_an_estimate_starts_at_its_first_position_measurement():
    # An observer restarted mid-run meets a VO that is already 40 mm in: it starts there.
    core = ObserverCore(ObserverConfig())
    out = _run(core, _frame_messages(100, stamp_ns=10**9, p=(40.0, -3.0, 2.0)))
    np.testing.assert_allclose(out[-1].p_hat, (40.0, -3.0, 2.0), atol=0.5)


def test_one_input_lagging_far_behind_never_restarts_the_estimate():
    clock = ManualClock()
    core = ObserverCore(clock=clock)
    for seq in range(200, 300):
        clock.now += 0.1
        _run(core, _frame_messages(seq, p=(seq * 0.1, 0, 0)))
    for seq in range(100, 110):  # a stalled publisher's backlog: old seqs, old stamps, one input
        clock.now += 0.1
        assert core.update(heading_input(seq)) == []
    (state,) = _run(core, _frame_messages(300, p=(30.0, 0, 0)))
    assert state.seq == 300 and np.linalg.norm(state.p_hat - [30.0, 0, 0]) < 5.0
    clock.now += 2.0
    core.poll()
    assert core.counters.restarts == 0 and core.counters.stale == 10


def test_a_heading_behind_the_camera_is_invalid_and_cannot_trap_the_estimate_backwards():
    core = ObserverCore(clock=ManualClock())
    # d_cam (0, 0, -1) once initialised d_hat at exactly -x, the antipode of every later heading,
    # where the gradient law has no gradient: it stayed there.
    (state,) = _run(core, [vo_input(0), heading_input(0, d_cam=(0.0, 0.0, -1.0)), looming_input(0)])
    assert core.counters.invalid == 1
    for seq in range(1, 20):
        (state,) = _run(core, _frame_messages(seq, p=(seq * 0.5, 0, 0)))
    assert state.d_hat @ [1.0, 0, 0] > np.cos(np.radians(2))
