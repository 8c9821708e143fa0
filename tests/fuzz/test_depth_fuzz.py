"""The depth service's subscribers (frame, lumens) under hostile input, then a clean run.

Hostile-but-valid input here: frames of any small size and intrinsics that pass decode, lumen
boxes outside the image, negative, degenerate (zero area) or 1e300 wide, lumens of a frame size
that is not the frame's, seqs repeated (frame or lumens twice), out of order and far apart.
Both depth estimates the service offers run: the photometric one and the trained U-Net.
"""

from __future__ import annotations

import functools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.depth.core import DepthCore
from shared.fake_bus import FakeBus
from shared.messages import Frame, LumenTrack, LumenTracks, Stream
from tests.fuzz import strategies as hs
from tests.fuzz.clean_inputs import CLEAN_SEQ, CLEAN_T0_NS, DEPTH_BOX, DEPTH_IMAGE, DEPTH_K, DEPTH_SIZE
from tests.fuzz.harness import (
    bus_logs,
    check_counted_and_logged,
    check_published_decode,
    counted,
    depth_step,
    fuzz_settings,
)


@functools.cache
def estimator(method: str):
    if method == "photometric":
        from services.depth.photometric import photometric_depth_mm

        return photometric_depth_mm
    from services.depth.network import load_depth_net, predict_depth_mm
    from shared.paths import models_dir

    weights = models_dir() / "depth_unet.pt"
    if not weights.is_file():
        pytest.skip("no depth U-Net weights in models/")
    model = load_depth_net(weights, threads=1)
    return lambda image: predict_depth_mm(model, image)


# Frames and lumens of the same few seqs, so that joins happen: sized right, or wrong.
near_seqs = st.integers(0, 6)
joinable_frames = st.booleans().flatmap(
    lambda hostile_K: hs.frames(
        seq=st.one_of(near_seqs, hs.seqs), image=hs.images(hs.W, hs.H), hostile_K=hostile_K
    )
)


@st.composite
def joinable_lumens(draw):
    tracks = draw(hs.lumen_tracks(seq=st.one_of(near_seqs, hs.seqs)))
    if draw(st.booleans()):  # the size of the frames they would join
        tracks = LumenTracks(tracks.seq, tracks.stamp_ns, hs.W, hs.H, tracks.tracks)
    return tracks


events = st.lists(
    st.one_of(
        hs.hostile(Stream.FRAME),
        hs.hostile(Stream.LUMENS),
        joinable_frames.map(lambda m: hs.Payload(Stream.FRAME, m.to_msgpack(), None, "joinable")),
        joinable_lumens().map(lambda m: hs.Payload(Stream.LUMENS, m.to_msgpack(), None, "joinable")),
    ),
    min_size=1,
    max_size=10,
)


def run_clean(bus, core, n: int = 6, lumens_first: bool = False) -> None:
    for k in range(n):
        seq, stamp = CLEAN_SEQ + k, CLEAN_T0_NS + k * 100_000_000
        frame = Frame.from_image(DEPTH_IMAGE, seq=seq, stamp_ns=stamp, K=DEPTH_K)
        tracks = LumenTracks(seq, stamp, DEPTH_SIZE, DEPTH_SIZE, (LumenTrack(7, DEPTH_BOX, 0.9, 0),))
        order = [(Stream.LUMENS, tracks), (Stream.FRAME, frame)]
        for stream, message in order if lumens_first == bool(k % 2) else order[::-1]:
            depth_step(bus, core, stream, message.to_msgpack())


def assert_sane_after_clean_run(published, n: int = 6) -> None:
    def clean(stream):
        return [m for m in published.get(stream, []) if CLEAN_SEQ <= m.seq < CLEAN_SEQ + n]

    assert [m.seq - CLEAN_SEQ for m in clean(Stream.DEPTH)] == list(range(n))
    headings = clean(Stream.HEADING)
    assert sorted(h.seq - CLEAN_SEQ for h in headings) == list(range(n)), "one heading per frame"
    for h in headings:
        assert h.valid and h.stamp_ns == CLEAN_T0_NS + (h.seq - CLEAN_SEQ) * 100_000_000
        u, v, w = DEPTH_K @ h.d_cam  # the heading looks into the lumen's box
        assert DEPTH_BOX[0] <= u / w <= DEPTH_BOX[2] and DEPTH_BOX[1] <= v / w <= DEPTH_BOX[3], (u / w, v / w)


@pytest.mark.parametrize("method", ["photometric", "network"])
def test_the_depth_service_survives_hostile_input_and_then_joins_a_clean_run(method):
    estimate = estimator(method)

    @fuzz_settings(40 if method == "network" else 60, deadline_ms=6000)
    @given(events=events, lumens_first=st.booleans())
    @counted(f"depth/frame+lumens ({method})")
    def run(events, lumens_first):
        bus, core = FakeBus("depth"), DepthCore(estimate)
        with bus_logs() as logs:
            for payload in events:
                depth_step(bus, core, payload.stream, payload.data)
            check_counted_and_logged(bus, [(p.stream, p.data) for p in events], logs)
        check_published_decode(bus)
        run_clean(bus, core, lumens_first=lumens_first)
        assert_sane_after_clean_run(check_published_decode(bus))

    run()


def test_the_clean_run_alone_gives_one_heading_per_frame_into_the_lumen():
    bus = FakeBus("depth")
    run_clean(bus, DepthCore(estimator("photometric")))
    assert_sane_after_clean_run(check_published_decode(bus))
