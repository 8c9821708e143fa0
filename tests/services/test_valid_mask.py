"""Every stage keeps to the frame's valid pixels (Frame.valid_mask_png): the detector, depth, VO, looming."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.depth.core import DepthCore
from services.detector.core import DetectorCore
from services.detector.model import Detections
from services.vo.core import VoCore
from services.vo.features import FEATURE_MARGIN_PX, FlowMatcher, make_matcher
from services.vo.looming import LoomingEstimator
from shared.errors import MessageError
from shared.fov import inner_mask
from shared.messages import Frame, encode_mask_png
from tests.layouts import layout_mask, scene

W = H = 200


def circle_mask() -> np.ndarray:
    return layout_mask((W, H), "circle", 100, 100, 90)


def masked_frame(seq: int = 0, image: np.ndarray | None = None, mask: np.ndarray | None = None) -> Frame:
    mask = circle_mask() if mask is None else mask
    if image is None:
        image = scene(H, W, np.random.default_rng(seq), (100, 100), 20)
    image = image.copy()
    image[mask == 0] = 0
    K = np.array([[180.0, 0, 99.5], [0, 180.0, 99.5], [0, 0, 1]])
    return Frame.from_image(
        image, seq=seq, stamp_ns=1_000_000 + seq * 40_000_000, K=K, roi_xywh=(50, 20, W, H),
        valid_mask_png=encode_mask_png(mask),
    )  # fmt: skip


def test_a_frame_carries_its_mask_and_crop_through_the_codec():
    frame = Frame.from_msgpack(masked_frame().to_msgpack())
    assert list(frame.roi_xywh) == [50, 20, W, H]
    assert np.array_equal(frame.valid_mask() > 0, circle_mask() > 0)
    assert len(frame.valid_mask_png) < 2000  # a two-level image is small as PNG


@pytest.mark.parametrize(
    "change,why",
    [
        (dict(roi_xywh=np.array([0, 0, 10, 10])), "crop for a"),
        (dict(roi_xywh=np.array([-1, 0, W, H])), "outside"),
        (dict(valid_mask_png=b"\x89PNG not really"), "not a PNG"),
        (dict(valid_mask_png=encode_mask_png(np.zeros((10, 20), np.uint8))), "20x10 mask"),
    ],
)
def test_a_bad_crop_or_mask_is_a_message_error(change, why):
    import dataclasses

    frame = masked_frame()
    with pytest.raises(ValueError, match=why):
        dataclasses.replace(frame, **change)


def test_a_mask_that_does_not_decode_is_a_message_error():
    frame = masked_frame()
    png = bytearray(frame.valid_mask_png)
    png[40:60] = b"\x00" * 20  # the image data, past the header
    broken = Frame(frame.seq, frame.stamp_ns, W, H, frame.encoding, frame.data, frame.K, None, bytes(png))
    with pytest.raises(MessageError, match="valid_mask_png"):
        broken.valid_mask()


class CornerAndCentre:
    """A network that 'finds' the dark black corner and the real lumen in the middle."""

    def detect(self, image):
        boxes = np.array([[0.0, 0.0, 30.0, 30.0], [85.0, 85.0, 115.0, 115.0]])
        return Detections(boxes, np.array([0.9, 0.8]), np.array([0, 0]))


def test_the_detector_drops_boxes_centred_off_the_valid_pixels():
    core = DetectorCore(CornerAndCentre())
    tracks = [core.update(masked_frame(i)) for i in range(4)]
    assert all(len(t.tracks) == 1 for t in tracks)
    assert np.allclose(tracks[-1].tracks[0].box_xyxy, [85, 85, 115, 115], atol=1.0)
    assert core.outside_mask == 4
    plain = DetectorCore(CornerAndCentre())
    unmasked = masked_frame()
    for i in range(4):
        out = plain.update(Frame(i, i + 1, W, H, unmasked.encoding, unmasked.data, unmasked.K))
    assert len(out.tracks) == 2  # without a mask both stand


def test_depth_is_zero_off_the_valid_pixels_so_the_heading_ignores_the_corners():
    core = DepthCore(lambda image: np.full(image.shape[:2], 30.0, np.float32))
    depth, _ = core.update_frame(masked_frame())
    mm = depth.depth_mm()
    mask = circle_mask()
    assert (mm[mask == 0] == 0).all() and (mm[mask > 0] == pytest.approx(30.0, abs=0.1))


def feature_frames(n=6):
    rng = np.random.default_rng(7)
    base = cv2.resize(rng.uniform(40, 230, (40, 40, 3)).astype(np.uint8), (W + 40, H + 40))
    return [masked_frame(i, base[2 * i : 2 * i + H, 3 * i : 3 * i + W]) for i in range(n)]


@pytest.mark.parametrize("backend", ["flow", "orb"])
def test_vo_features_stay_off_the_mask_edge(backend):
    frame = feature_frames(1)[0]
    allowed = inner_mask(frame.valid_mask(), FEATURE_MARGIN_PX)
    matcher = make_matcher(backend)
    matcher.mask = allowed
    m = matcher.match(cv2.cvtColor(frame.image(), cv2.COLOR_BGR2GRAY))
    assert len(m) > 20
    u, v = np.round(m.cur_pts).astype(int).T
    assert (allowed[v, u] > 0).all()
    plain = make_matcher(backend).match(cv2.cvtColor(frame.image(), cv2.COLOR_BGR2GRAY))
    pu, pv = np.round(plain.cur_pts).astype(int).T
    assert (allowed[np.clip(pv, 0, H - 1), np.clip(pu, 0, W - 1)] == 0).any()  # the edge draws corners


def test_flow_tracks_that_slide_onto_the_mask_are_dropped():
    frames = feature_frames(2)
    matcher = FlowMatcher()
    matcher.mask = inner_mask(frames[0].valid_mask(), FEATURE_MARGIN_PX)
    matcher.match(cv2.cvtColor(frames[0].image(), cv2.COLOR_BGR2GRAY))
    m = matcher.match(cv2.cvtColor(frames[1].image(), cv2.COLOR_BGR2GRAY))
    u, v = np.round(m.cur_pts).astype(int).T
    assert (matcher.mask[v, u] > 0).all()


def test_the_vo_core_takes_the_mask_from_the_frames():
    core = VoCore()
    for frame in feature_frames(4):
        core.update_frame(frame)
    allowed = inner_mask(circle_mask(), FEATURE_MARGIN_PX)
    assert np.array_equal(core._vo.matcher.mask, allowed)
    assert np.array_equal(core._looming.mask, allowed)


def test_looming_uses_only_pixels_inside_the_mask():
    frames = feature_frames(2)
    est = LoomingEstimator(frames[0].K)
    est.mask = inner_mask(frames[0].valid_mask(), FEATURE_MARGIN_PX)
    grays = [cv2.cvtColor(f.image(), cv2.COLOR_BGR2GRAY) for f in frames]
    est.update(grays[0], 0.0)
    cue = est.update(grays[1], 0.04)
    plain = LoomingEstimator(frames[0].K)
    plain.update(grays[0], 0.0)
    assert 0 < cue.n_features < plain.update(grays[1], 0.04).n_features


def test_a_box_that_is_not_finite_is_not_inside():
    from services.detector.core import centres_inside

    boxes = np.array([[90.0, 90, 110, 110], [np.nan, 0, 10, 10], [-40.0, 95, -20, 105]])
    assert list(centres_inside(boxes, circle_mask())) == [True, False, False]
