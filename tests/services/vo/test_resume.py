"""A restarted VO service goes on in the world frame it left, from the observer's fused pose."""

import dataclasses
import threading
import time

import numpy as np

from services.vo.core import VoCore
from services.vo.loops import LoopConfig
from services.vo.service import resume_from_fused_pose, run
from shared.fake_bus import FakeBus
from shared.messages import FusedState, ObserverStatus, Stream
from tests.helpers import example


def _fused(stamp_ns: int, status=ObserverStatus.OK):
    state = example(FusedState, map=None)
    return dataclasses.replace(state, stamp_ns=stamp_ns, status=status, p_hat=np.array([40.0, -3.0, 2.0]))


def _first_pose(bus, sim_run):
    core = VoCore()
    resume_from_fused_pose(bus, core)
    pose, _ = core.update_frame(sim_run.frames[0])
    return pose.T_world_cam


def test_a_restarted_vo_starts_at_the_fused_pose(sim_run):
    bus = FakeBus("vo")
    state = _fused(time.time_ns())
    bus.serve_latest(Stream.STATE, lambda: state)
    T = _first_pose(bus, sim_run)
    np.testing.assert_allclose(T, state.T_world_cam())


def test_a_cold_start_or_another_runs_state_starts_at_the_origin(sim_run):
    nobody = FakeBus("vo")
    old = FakeBus("vo")
    old.serve_latest(Stream.STATE, lambda: _fused(time.time_ns() - 60 * 10**9))
    unsure = FakeBus("vo")
    unsure.serve_latest(Stream.STATE, lambda: _fused(time.time_ns(), ObserverStatus.INITIALIZING))
    for bus in (nobody, old, unsure):
        np.testing.assert_allclose(_first_pose(bus, sim_run)[:3, 3], 0.0)


def test_the_loop_closers_counters_are_served_with_the_vos(sim_run):
    bus = FakeBus("vo")
    stop = threading.Event()
    stop.set()  # attach, announce, and return
    core = VoCore(loop_config=LoopConfig())
    run(bus, core, stop)
    assert bus.snapshot()["counters"]["loops"] == {}  # no frame yet, no closer
    core.update_frame(sim_run.frames[0])
    counters = bus.snapshot()["counters"]["loops"]
    assert {"places", "queries", "closures", "gated", "unconfirmed"} <= set(counters)
    assert counters["closures"] == 0
