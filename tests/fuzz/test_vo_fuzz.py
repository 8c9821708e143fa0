"""The VO service's subscribers (frame, depth) under hostile input, then a clean run.

Hostile-but-valid input here: frames of any small size (1x1 included), flat or noisy, with
intrinsics that pass decode but are extreme, seqs repeated, going back, or beyond 2**31, stamps
equal or backwards (the looming cue's dt), depth maps of another size than the frames (0xN too),
negative, zero or huge.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.vo.core import VoCore
from shared.fake_bus import FakeBus
from shared.messages import DepthEncoding, DepthMap, Frame, Stream, TrackingState
from tests.fuzz import strategies as hs
from tests.fuzz.clean_inputs import CLEAN_SEQ, CLEAN_T0_NS, VO_IMAGES, VO_K, VO_SIZE
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    check_published_decode,
    counted,
    fuzz_settings,
    vo_step,
)

# Hostile input that reaches deep into the VO: frames of the scene (so features are found and a map
# is made) with hostile seqs and stamps, and depth maps of the seqs the frames have, sized wrong.
near_seqs = st.integers(0, 8)
scene_frames = st.booleans().flatmap(
    lambda hostile_K: hs.frames(
        seq=st.one_of(near_seqs, hs.seqs),
        image=st.sampled_from(VO_IMAGES) | hs.images(),
        hostile_K=hostile_K,
    )
)
sized_depths = hs.depth_maps(
    seq=st.one_of(near_seqs, hs.seqs),
    shape=st.sampled_from(
        [
            (VO_SIZE, VO_SIZE),
            (0, VO_SIZE),
            (VO_SIZE, 0),
            (0, 0),
            (hs.H, hs.W),
            (1, 1),
            (VO_SIZE // 2, VO_SIZE),
        ]
    ),
)
events = st.lists(
    st.one_of(
        hs.hostile(Stream.FRAME),
        hs.hostile(Stream.DEPTH),
        scene_frames.map(lambda m: hs.Payload(Stream.FRAME, m.to_msgpack(), None, "scene")),
        sized_depths.map(lambda m: hs.Payload(Stream.DEPTH, m.to_msgpack(), None, "sized")),
    ),
    min_size=1,
    max_size=10,
)


def run_clean(bus, core) -> None:
    for k, image in enumerate(VO_IMAGES):
        seq, stamp = CLEAN_SEQ + k, CLEAN_T0_NS + k * 100_000_000
        depth = DepthMap.from_mm(
            np.full((VO_SIZE, VO_SIZE), 80.0), seq=seq, stamp_ns=stamp, encoding=DepthEncoding.FLOAT16
        )
        vo_step(bus, core, Stream.DEPTH, depth.to_msgpack())
        vo_step(
            bus, core, Stream.FRAME, Frame.from_image(image, seq=seq, stamp_ns=stamp, K=VO_K).to_msgpack()
        )


def assert_sane_after_clean_run(published) -> None:
    poses = [p for p in published.get(Stream.VO, []) if CLEAN_SEQ <= p.seq < CLEAN_SEQ + len(VO_IMAGES)]
    assert [p.seq - CLEAN_SEQ for p in poses] == list(range(len(VO_IMAGES)))
    tracked = [p for p in poses if p.state is TrackingState.TRACKING]
    assert len(tracked) >= 5, [p.state.value for p in poses]
    # the camera moves as the scene says, mostly forward along its z: seen in the world, wherever it started
    moved = tracked[-1].T_world_cam[:3, 3] - tracked[0].T_world_cam[:3, 3]
    assert moved @ (tracked[0].T_world_cam[:3, :3] @ [0.8, 0.3, 1.5]) > 0, moved
    cues = [m for m in published.get(Stream.LOOMING, []) if CLEAN_SEQ < m.seq < CLEAN_SEQ + len(VO_IMAGES)]
    assert len(cues) >= len(VO_IMAGES) - 2 and all(c.valid for c in cues)
    assert np.median([c.rho_dot_median for c in cues]) > 0  # insertion looms outward


@fuzz_settings(60, deadline_ms=6000)
@given(events=events)
@counted("vo/frame+depth")
def test_the_vo_survives_hostile_input_and_then_tracks_a_clean_run(events):
    bus, core = FakeBus("vo"), VoCore()
    with bus_logs() as logs:
        for payload in events:
            vo_step(bus, core, payload.stream, payload.data)
        check_counted_and_logged(bus, [(p.stream, p.data) for p in events], logs)
    check_published_decode(bus)
    run_clean(bus, core)
    assert_sane_after_clean_run(check_published_decode(bus))


def test_the_clean_run_alone_is_tracked():
    bus = FakeBus("vo")
    run_clean(bus, VoCore())
    assert_sane_after_clean_run(check_published_decode(bus))


now_stamps = st.integers(-(10**9), 10**9).map(lambda d: time.time_ns() + d)  # this run's, to the VO


# services/vo/service.py logs np.round(state.p_hat, 1), which overflows (a RuntimeWarning, harmless in
# the service) for a position near 1.8e308: reported; only that warning is let through, and only here.
@pytest.mark.filterwarnings("ignore:overflow encountered in multiply:RuntimeWarning")
@fuzz_settings(40, deadline_ms=6000)
@given(state=hs.fused_states(stamp=now_stamps), served=st.booleans())
@counted("vo/state (resume query)")
def test_a_restarted_vo_resumes_from_any_fused_state_it_is_served_and_still_tracks(state, served):
    from services.vo.service import resume_from_fused_pose

    bus, core = FakeBus("vo"), VoCore()
    if served:
        bus.serve_latest(Stream.STATE, lambda: state)
    resume_from_fused_pose(bus, core)
    run_clean(bus, core)
    published = check_published_decode(bus)
    assert_sane_after_clean_run(published)
    start = published[Stream.VO][0].T_world_cam[:3, 3]
    assert np.abs(start).max() <= 1e6  # never resumed from a place no tip can be
