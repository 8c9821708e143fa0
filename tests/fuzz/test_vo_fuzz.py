"""The VO service's subscribers (frame, depth) under hostile input, then a clean run.

Hostile-but-valid input here: frames of any small size (1x1 included), flat or noisy, with
intrinsics that pass decode but are extreme, seqs repeated, going back, or beyond 2**31, stamps
equal or backwards (the looming cue's dt), depth maps of another size than the frames (0xN too),
negative, zero or huge.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.vo.core import VoCore
from shared.camera import Intrinsics
from shared.fake_bus import FakeBus
from shared.messages import DepthEncoding, DepthMap, Frame, Stream, TrackingState
from tests.fuzz import strategies as hs
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    check_published_decode,
    counted,
    fuzz_settings,
    vo_step,
)

CLEAN_SEQ = 10**13
CLEAN_T0_NS = 10**18
SIZE = 96
K_CLEAN = Intrinsics.default_for(SIZE, SIZE).K


class Scene:
    """Bright blobs at random depths, seen by a camera moving forward (and a little sideways)."""

    def __init__(self, seed: int = 1) -> None:
        rng = np.random.default_rng(seed)
        n = 400
        self.points = np.c_[rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(40, 120, n)]
        self.shade = rng.uniform(60, 255, n)

    def image(self, k: int) -> np.ndarray:
        X = self.points - [0.8 * k, 0.3 * k, 1.5 * k]
        front = X[:, 2] > 5
        uv = X[front] @ K_CLEAN.T
        uv = uv[:, :2] / uv[:, 2:3]
        image = np.full((SIZE, SIZE), 30, np.float32)
        for (u, v), shade, z in zip(uv, self.shade[front], X[front, 2], strict=True):
            if -5 < u < SIZE + 5 and -5 < v < SIZE + 5:
                centre = (int(round(u * 4)), int(round(v * 4)))
                cv2.circle(image, centre, max(4, int(240 / z)), float(shade), -1, cv2.LINE_AA, shift=2)
        image = cv2.GaussianBlur(image, (0, 0), 0.8)
        return cv2.cvtColor(image.clip(0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


SCENE = Scene()
CLEAN_IMAGES = [SCENE.image(k) for k in range(16)]

# Hostile input that reaches deep into the VO: frames of the scene (so features are found and a map
# is made) with hostile seqs and stamps, and depth maps of the seqs the frames have, sized wrong.
near_seqs = st.integers(0, 8)
scene_frames = st.booleans().flatmap(
    lambda hostile_K: hs.frames(
        seq=st.one_of(near_seqs, hs.seqs),
        image=st.sampled_from(CLEAN_IMAGES) | hs.images(),
        hostile_K=hostile_K,
    )
)
sized_depths = hs.depth_maps(
    seq=st.one_of(near_seqs, hs.seqs),
    shape=st.sampled_from(
        [(SIZE, SIZE), (0, SIZE), (SIZE, 0), (0, 0), (hs.H, hs.W), (1, 1), (SIZE // 2, SIZE)]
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
    for k, image in enumerate(CLEAN_IMAGES):
        seq, stamp = CLEAN_SEQ + k, CLEAN_T0_NS + k * 100_000_000
        depth = DepthMap.from_mm(
            np.full((SIZE, SIZE), 80.0), seq=seq, stamp_ns=stamp, encoding=DepthEncoding.FLOAT16
        )
        vo_step(bus, core, Stream.DEPTH, depth.to_msgpack())
        vo_step(
            bus, core, Stream.FRAME, Frame.from_image(image, seq=seq, stamp_ns=stamp, K=K_CLEAN).to_msgpack()
        )


def assert_sane_after_clean_run(published) -> None:
    poses = [p for p in published.get(Stream.VO, []) if CLEAN_SEQ <= p.seq < CLEAN_SEQ + len(CLEAN_IMAGES)]
    assert [p.seq - CLEAN_SEQ for p in poses] == list(range(len(CLEAN_IMAGES)))
    tracked = [p for p in poses if p.state is TrackingState.TRACKING]
    assert len(tracked) >= 5, [p.state.value for p in poses]
    # the camera moves as the scene says, mostly forward along its z: seen in the world, wherever it started
    moved = tracked[-1].T_world_cam[:3, 3] - tracked[0].T_world_cam[:3, 3]
    assert moved @ (tracked[0].T_world_cam[:3, :3] @ [0.8, 0.3, 1.5]) > 0, moved
    cues = [m for m in published.get(Stream.LOOMING, []) if CLEAN_SEQ < m.seq < CLEAN_SEQ + len(CLEAN_IMAGES)]
    assert len(cues) >= len(CLEAN_IMAGES) - 2 and all(c.valid for c in cues)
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
