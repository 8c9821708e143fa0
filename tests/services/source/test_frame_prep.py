"""The source's frame preparation: --roi, deinterlacing, the field of view, its crop and mask."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.source.core import FrameSource, FrameSourceConfig
from services.source.frame_prep import FramePrep, FramePrepConfig, comb_ratio, deinterlace_fields
from services.source.readers import CapturedImage
from shared.camera import Intrinsics
from shared.errors import ConfigError
from shared.messages import Frame, FrameEncoding, Stream, TruthPose
from tests.layouts import processor_frames

SIZE, CX, CY, R = (720, 576), 300, 288, 250  # a circle left of centre, text to its right
BOX = (CX - R, CY - R, 2 * R + 1, 2 * R + 1)  # the circle's bounding box, px


def near(a, b, px=2) -> bool:
    return max(abs(int(u) - int(v)) for u, v in zip(a, b, strict=True)) <= px


def captured(frames, t0=0.0):
    return [
        CapturedImage(f.shape[1], f.shape[0], t0 + i / 25, image_bgr=f, name=str(i))
        for i, f in enumerate(frames)
    ]


def frames_from(source: FrameSource, items) -> list[Frame]:
    out = []
    for item in items:
        out += [Frame.from_msgpack(p) for s, p in source.update(item) if s is Stream.FRAME]
    out += [Frame.from_msgpack(p) for s, p in source.finish() if s is Stream.FRAME]
    return out


def test_auto_crops_to_the_field_of_view_and_the_intrinsics_follow(tmp_path):
    frames, truth = processor_frames(SIZE, "circle", CX, CY, R, n=12)
    calib = Intrinsics(720, 576, 400.0, 410.0, 310.0, 280.0)
    (tmp_path / "k.json").write_text(__import__("json").dumps(calib.to_json()))
    prep = FramePrepConfig(fov="auto", max_side=None)  # the crop as it is (scaling: its own test)
    source = FrameSource(FrameSourceConfig(str(tmp_path / "k.json"), prep=prep))
    out = frames_from(source, captured(frames))
    assert [f.seq for f in out] == list(range(12))  # every frame, in order, the warm-up ones too
    x, y, w, h = (int(v) for v in out[0].roi_xywh)
    assert near((x, y, w, h), BOX)
    assert (out[0].width, out[0].height) == (w, h)
    # The principal point moves with the crop; the focal lengths do not.
    assert out[0].K[0, 2] == pytest.approx(310.0 - x) and out[0].K[1, 2] == pytest.approx(280.0 - y)
    assert out[0].K[0, 0] == pytest.approx(400.0) and out[0].K[1, 1] == pytest.approx(410.0)
    # The same content: the crop's pixels are the frame's.
    assert np.array_equal(out[3].image(), frames[3][y : y + h, x : x + w])
    mask = out[0].valid_mask()
    assert np.array_equal(mask > 0, truth[y : y + h, x : x + w] > 0) or (
        ((mask > 0) != (truth[y : y + h, x : x + w] > 0)).mean() < 0.01
    )
    assert all(f.valid_mask_png == out[0].valid_mask_png for f in out)  # one mask for the run


def test_a_typical_scope_is_placed_on_the_field_of_view_not_the_processor_frame():
    frames, _ = processor_frames(SIZE, "octagon", CX, CY, R, n=8)
    out = frames_from(FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto"))), captured(frames))
    f = out[0]
    assert f.K[0, 0] == pytest.approx(Intrinsics.default_for(f.width, f.height).fx)
    assert f.K[0, 2] == pytest.approx((f.width - 1) / 2)


def test_held_frames_keep_their_capture_stamps_and_truth():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    clock = iter(range(1000, 2000, 10))
    source = FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto")), clock_ns=lambda: next(clock))
    items = [
        CapturedImage(720, 576, i / 25, image_bgr=f, truth_T_world_cam=np.eye(4))
        for i, f in enumerate(frames)
    ]
    outputs = []
    for item in items:
        outputs.append(source.update(item))
    assert all(o == [] for o in outputs[:-1])  # held while the field of view is found
    released = outputs[-1]
    stamps = [Frame.from_msgpack(p).stamp_ns for s, p in released if s is Stream.FRAME]
    truths = [TruthPose.from_msgpack(p).stamp_ns for s, p in released if s is Stream.TRUTH]
    assert stamps == truths == list(range(1000, 1080, 10))


def test_a_short_source_flushes_what_it_held():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=3)
    out = frames_from(FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto"))), captured(frames))
    assert len(out) == 3 and near(out[0].roi_xywh, BOX)


def test_a_plain_image_passes_through_unchanged_under_auto(tmp_path):
    rng = np.random.default_rng(0)
    image = cv2.resize(rng.uniform(60, 200, (12, 12, 3)).astype(np.uint8), (256, 256))
    ok, jpeg = cv2.imencode(".jpg", image)
    item = CapturedImage(256, 256, 0.0, jpeg=jpeg.tobytes())
    out = frames_from(FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto"))), [item] * 8)
    assert all(f.encoding is FrameEncoding.JPEG and f.data == jpeg.tobytes() for f in out)
    assert out[0].roi_xywh is None and out[0].valid_mask_png is None


def test_roi_then_field_of_view_reports_the_crop_in_the_frame_as_received():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    wide = [np.concatenate([np.zeros((576, 100, 3), np.uint8), f, f], axis=1) for f in frames]  # side by side
    prep = FramePrepConfig(fov="auto", roi_xywh=(100, 0, 720, 576), max_side=None)
    out = frames_from(FrameSource(FrameSourceConfig(prep=prep)), captured(wide))
    x, y, w, h = (int(v) for v in out[0].roi_xywh)
    assert near((x, y, w, h), (BOX[0] + 100, BOX[1], BOX[2], BOX[3]))
    assert np.array_equal(out[0].image(), wide[0][y : y + h, x : x + w])


def test_an_roi_outside_the_frame_is_a_config_error():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=1)
    prep = FramePrep(FramePrepConfig(fov="none", roi_xywh=(600, 0, 300, 300)))
    with pytest.raises(ConfigError, match="--roi 600,0,300,300 reaches outside the 720x576 frame"):
        prep.update(frames[0], None, 0)


def test_a_new_frame_size_finds_the_field_of_view_again():
    small, _ = processor_frames((720, 480), "octagon", 250, 240, 210, n=8, seed=1)
    large, _ = processor_frames((1920, 1080), "circle", 700, 540, 480, n=8, seed=2)
    source = FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto")))
    out = frames_from(source, captured(small) + captured(large, 1.0))
    assert len(out) == 16
    assert near(out[0].roi_xywh, (40, 30, 421, 421), 3)
    assert near(out[-1].roi_xywh, (220, 60, 961, 961), 3)
    assert source.prep.detections == 2


def test_a_black_surround_that_lights_up_finds_the_field_of_view_again():
    first, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    second, _ = processor_frames(SIZE, "circle", 400, 288, 280, n=60, seed=3)  # another layout
    source = FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto")))
    out = frames_from(source, captured(first) + captured(second, 1.0))
    assert source.prep.detections == 2
    assert near(out[-1].roi_xywh, (120, 8, 561, 561), 3)


def test_fov_none_publishes_the_whole_frame_and_a_file_mask_is_used(tmp_path):
    frames, truth = processor_frames(SIZE, "circle", CX, CY, R, n=2)
    out = frames_from(
        FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="none", roi_xywh=(0, 0, 720, 576)))),
        captured(frames),
    )
    assert (out[0].width, out[0].height) == SIZE and out[0].valid_mask_png is None
    cv2.imwrite(str(tmp_path / "m.png"), truth)
    out = frames_from(
        FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov=str(tmp_path / "m.png")))), captured(frames)
    )
    assert near(out[0].roi_xywh, BOX, 1)


def test_interlaced_frames_are_found_and_deinterlaced():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    combed = []
    for a, b in zip(frames, frames[1:] + frames[:1], strict=True):  # two fields, 40 ms apart
        c = a.copy()
        c[1::2] = np.roll(b, 9, axis=1)[1::2]
        combed.append(c)
    gray = cv2.cvtColor(combed[0], cv2.COLOR_BGR2GRAY)
    assert comb_ratio(gray) > 1.15 > comb_ratio(cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY))
    assert comb_ratio(cv2.cvtColor(deinterlace_fields(combed[0]), cv2.COLOR_BGR2GRAY)) < 1.15
    prep = FramePrep(FramePrepConfig(fov="auto", deinterlace="auto"))
    out = [p for f in combed for _t, p in prep.update(f, None, 0)]
    assert prep._interlaced is True
    assert comb_ratio(cv2.cvtColor(out[0].image_bgr, cv2.COLOR_BGR2GRAY)) < 1.15


def test_progressive_video_is_not_deinterlaced():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    prep = FramePrep(FramePrepConfig(fov="auto", deinterlace="auto"))
    for f in frames:
        prep.update(f, None, 0)
    assert prep._interlaced is False


def test_a_bad_deinterlace_mode_is_a_config_error():
    with pytest.raises(ConfigError, match="--deinterlace"):
        FramePrepConfig(deinterlace="sometimes")


def test_a_large_field_of_view_is_scaled_down_to_the_pixel_budget_and_its_intrinsics_with_it():
    frames, truth = processor_frames((1920, 1080), "circle", 700, 540, 480, n=8)
    calib = Intrinsics(1920, 1080, 1000.0, 1000.0, 700.0, 540.0)
    prep = FramePrep(FramePrepConfig(fov="auto", max_side=480))
    out = [p for f in frames for _t, p in prep.update(f, calib, 0)]
    x, y, w, h = out[0].roi_xywh
    assert near((x, y, w, h), (220, 60, 961, 961), 3)  # the crop, in the frame as received
    # Scaled so that the circle holds 480 x 480 valid pixels, as many as a square view 480 px across:
    # its box is then 480 / sqrt(pi / 4) = 542 px.
    side = out[0].image_bgr.shape[0]
    assert out[0].image_bgr.shape[:2] == (side, side) and out[0].mask.shape == (side, side)
    assert side == pytest.approx(480 / math.sqrt(math.pi / 4), abs=3)
    assert np.count_nonzero(out[0].mask) == pytest.approx(480 * 480, rel=0.02)
    s = side / w
    assert out[0].intrinsics.fx == pytest.approx(1000.0 * s, rel=1e-3)
    assert out[0].intrinsics.cx == pytest.approx((700.0 - x + 0.5) * s - 0.5, abs=0.01)
    frame = Frame.from_image(
        out[0].image_bgr, seq=0, stamp_ns=1, K=out[0].intrinsics.K, roi_xywh=out[0].roi_xywh
    )  # the published frame accepts a crop scaled as a whole
    assert frame.width == side


def test_a_file_is_read_ahead_so_no_frame_is_held_back(tmp_path, monkeypatch):
    import threading

    import services.source.service as service
    from shared.fake_bus import FakeBus

    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=10)
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), f)
    outputs_per_image: list[int] = []
    cores: list[FrameSource] = []

    class Counting(FrameSource):
        def __init__(self, config):
            super().__init__(config)
            cores.append(self)

        def update(self, item):
            out = super().update(item)
            outputs_per_image.append(sum(s is Stream.FRAME for s, _ in out))
            return out

    monkeypatch.setattr(service, "FrameSource", Counting)
    prep = FramePrepConfig(fov="auto")
    config = service.SourceConfig(f"images:{tmp_path}", frame_source=FrameSourceConfig(prep=prep), linger_s=0)
    service.run(FakeBus(), config, threading.Event())
    assert outputs_per_image == [1] * 10  # each image its frame at once: none held for the warm-up
    assert cores[0].prep.detections == 1 and near(cores[0].prep._fov.bbox_xywh, BOX)


def test_intrinsics_with_distortion_are_undistorted_before_the_field_of_view():
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=8)
    calib = Intrinsics(720, 576, 420.0, 420.0, 300.0, 288.0, dist=(-0.3, 0.1, 0.0, 0.0, 0.0))
    prep = FramePrep(FramePrepConfig(fov="auto", max_side=None))
    out = [p for f in frames for _t, p in prep.update(f, calib, 0)]
    assert out[0].intrinsics.dist == () or not any(out[0].intrinsics.dist)  # a pinhole image now
    from shared.calibration import Undistorter

    undistorted = Undistorter.for_intrinsics(calib).apply(frames[0])
    x, y, w, h = out[0].roi_xywh
    assert np.array_equal(out[0].image_bgr, undistorted[y : y + h, x : x + w])
    assert not np.array_equal(out[0].image_bgr, frames[0][y : y + h, x : x + w])


def test_black_frames_at_the_start_do_not_settle_the_field_of_view():
    black = [np.random.default_rng(i).integers(0, 4, (576, 720, 3)).astype(np.uint8) for i in range(8)]
    frames, _ = processor_frames(SIZE, "circle", CX, CY, R, n=60)
    source = FrameSource(FrameSourceConfig(prep=FramePrepConfig(fov="auto", max_side=None)))
    out = frames_from(source, captured(black) + captured(frames, 1.0))
    assert out[0].roi_xywh is None  # the light was off: the whole frame, for now
    assert source.prep.detections == 2 and near(out[-1].roi_xywh, BOX)


def test_a_new_frame_size_during_the_search_releases_the_held_frames_with_their_own_view():
    small, _ = processor_frames((720, 480), "octagon", 250, 240, 210, n=3, seed=1)
    large, _ = processor_frames((1920, 1080), "circle", 700, 540, 480, n=8, seed=2)
    prep = FramePrep(FramePrepConfig(fov="auto", max_side=None))
    out = [(t, p) for i, f in enumerate(small + large) for t, p in prep.update(f, None, i)]
    assert [t for t, _p in out] == list(range(11))  # every frame, once, in order
    assert all(near(p.roi_xywh, (40, 30, 421, 421), 3) for _t, p in out[:3])
    assert all(near(p.roi_xywh, (220, 60, 961, 961), 3) for _t, p in out[3:])
    assert prep.detections == 2
