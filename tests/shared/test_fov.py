"""The field of view and the overlays, found on synthetic processor layouts (shared/fov.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.errors import ConfigError
from shared.fov import (
    FieldOfView,
    OverlayFinder,
    detect_field_of_view,
    field_of_view_from_file,
    inner_mask,
    parse_roi,
)
from tests.layouts import layout_mask, processor_frames, scene


def border_error_px(found: np.ndarray, truth: np.ndarray) -> float:
    """The largest distance from a pixel where the masks differ to the true region's border."""
    differ = (found > 0) != (truth > 0)
    if not differ.any():
        return 0.0
    inside = cv2.distanceTransform((truth > 0).astype(np.uint8), cv2.DIST_L2, 5)
    outside = cv2.distanceTransform((truth == 0).astype(np.uint8), cv2.DIST_L2, 5)
    return float(np.maximum(inside, outside)[differ].max())


def bbox_error_px(a, b) -> int:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    return max(abs(ax - bx), abs(ay - by), abs(ax + aw - bx - bw), abs(ay + ah - by - bh))


LAYOUTS = [
    ((720, 576), "circle", 300, 288, 250),
    ((720, 576), "octagon", 290, 288, 260),
    ((720, 480), "octagon", 250, 240, 210),  # off-centre, text to the right
    ((1920, 1080), "circle", 700, 540, 480),
    ((720, 576), "circle", 230, 300, 200),  # small and low
]


@pytest.mark.parametrize("size,shape,cx,cy,r", LAYOUTS)
def test_the_field_of_view_is_found_within_two_pixels_of_its_border(size, shape, cx, cy, r):
    frames, truth = processor_frames(size, shape, cx, cy, r)
    fov = detect_field_of_view(frames)
    assert border_error_px(fov.mask, truth) <= 2.0
    assert bbox_error_px(fov.bbox_xywh, cv2.boundingRect(truth)) <= 2


@pytest.mark.parametrize("shape", ["circle", "octagon"])
def test_a_dark_lumen_that_never_leaves_the_edge_does_not_notch_the_region(shape):
    frames, truth = processor_frames((720, 576), shape, 300, 288, 250, static_lumen_at_edge=True)
    fov = detect_field_of_view(frames)
    assert bbox_error_px(fov.bbox_xywh, cv2.boundingRect(truth)) <= 2
    assert border_error_px(fov.mask, truth) <= 2.0


def test_text_beside_the_field_of_view_is_left_out_of_it():
    frames, truth = processor_frames((720, 576), "octagon", 290, 288, 260)
    fov = detect_field_of_view(frames)
    x, y, w, h = fov.bbox_xywh
    assert x + w <= 290 + 260 + 3  # the text starts 12 px right of the view


def test_a_frame_without_a_black_border_is_whole():
    rng = np.random.default_rng(1)
    frames = [scene(240, 320, rng, (160, 120), 30) for _ in range(4)]
    fov = detect_field_of_view(frames)
    assert fov.is_whole_frame and fov.bbox_xywh == (0, 0, 320, 240)


def test_one_frame_is_enough_when_nothing_dark_touches_the_edge():
    frames, truth = processor_frames((720, 576), "circle", 360, 288, 260, n=1)
    assert border_error_px(detect_field_of_view(frames[:1]).mask, truth) <= 2.0


def test_a_mask_file_is_read_as_an_image_or_json(tmp_path):
    truth = layout_mask((720, 576), "circle", 300, 288, 250)
    cv2.imwrite(str(tmp_path / "mask.png"), truth)
    assert np.array_equal(field_of_view_from_file(tmp_path / "mask.png", 720, 576).mask, truth)
    half = field_of_view_from_file(tmp_path / "mask.png", 360, 288)  # one mask for any capture size
    assert half.mask.shape == (288, 360)
    (tmp_path / "c.json").write_text('{"circle": [300, 288, 250]}')
    assert border_error_px(field_of_view_from_file(tmp_path / "c.json", 720, 576).mask, truth) <= 1.5
    (tmp_path / "p.json").write_text('{"polygon": [[10, 10], [100, 10], [100, 80]]}')
    assert field_of_view_from_file(tmp_path / "p.json", 200, 100).bbox_xywh[:2] == (10, 10)


@pytest.mark.parametrize(
    "content,why",
    [("{}", "polygon"), ('{"polygon": [[1, 2]]}', "3 points"), ("not json", "not JSON"), (None, "not found")],
)
def test_a_bad_mask_file_is_one_clear_error(tmp_path, content, why):
    path = tmp_path / "m.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match="--fov"):
        field_of_view_from_file(path, 100, 100)


def test_roi_parsing():
    assert parse_roi("10,20,300,200") == (10, 20, 300, 200)
    for bad in ("10,20,300", "a,b,c,d", "-1,0,100,100", "0,0,8,100"):
        with pytest.raises(ConfigError, match="--roi"):
            parse_roi(bad)


def test_static_graphics_inside_the_view_are_found_while_the_scene_moves():
    rng = np.random.default_rng(3)
    h, w = 300, 300
    fov = layout_mask((w, h), "circle", 150, 150, 140)
    finder = OverlayFinder()
    decided = None
    for i in range(40):
        frame = cv2.cvtColor(scene(h, w, rng, (150 + 40 * np.cos(i), 150), 30), cv2.COLOR_BGR2GRAY)
        cv2.putText(frame, "A5", (60, 120), cv2.FONT_HERSHEY_SIMPLEX, 0.8, 255, 2)  # burnt in
        frame[fov == 0] = 0
        decided = finder.update(frame, fov) if decided is None else decided
    assert decided is not None
    text = np.zeros((h, w), np.uint8)
    cv2.putText(text, "A5", (60, 120), cv2.FONT_HERSHEY_SIMPLEX, 0.8, 255, 2)
    assert (decided[text > 0] > 0).mean() > 0.9  # the glyphs are masked
    assert (decided[(fov > 0) & (text == 0)] > 0).mean() < 0.03  # and little else


def test_a_still_scene_proves_nothing_about_overlays():
    rng = np.random.default_rng(4)
    frame = cv2.cvtColor(scene(200, 200, rng, (100, 100), 20), cv2.COLOR_BGR2GRAY)
    finder = OverlayFinder()
    fov = np.full((200, 200), 255, np.uint8)
    assert all(finder.update(frame, fov) is None for _ in range(60))


def test_the_inner_mask_keeps_feature_patches_off_the_edge():
    mask = layout_mask((200, 200), "circle", 100, 100, 80)
    inner = inner_mask(mask, 7)
    assert inner[100, 100] == 255 and inner[100, 25] == 0 and inner[100, 190] == 0
    assert inner_mask(FieldOfView.whole(50, 40).mask, 3)[0, 0] == 0  # the frame's edge too


@pytest.mark.parametrize("corner", [(0, 0), (320, 240), (0, 240)])
def test_a_dark_lumen_in_the_corner_of_a_plain_image_is_no_field_of_view(corner):
    rng = np.random.default_rng(5)
    frames = [scene(240, 320, rng, corner, 70) for _ in range(6)]  # the lumen never moves
    assert detect_field_of_view(frames).is_whole_frame


def test_a_circle_cut_by_the_frame_is_still_found():
    frames, truth = processor_frames((1920, 1080), "circle", 800, 540, 600, text=False)  # cut top and bottom
    fov = detect_field_of_view(frames)
    assert border_error_px(fov.mask, truth) <= 2.0


@pytest.mark.parametrize("shape", ["circle", "octagon"])
def test_invalid_pixels_are_filled_with_the_image_mirrored_across_the_edge(shape):
    from shared.fov import fill_invalid

    mask = layout_mask((200, 200), shape, 100, 100, 99)
    image = scene(200, 200, np.random.default_rng(2), (100, 100), 20)
    image[mask == 0] = 0
    filled = fill_invalid(image, mask)
    assert np.array_equal(filled[mask > 0], image[mask > 0])  # the image itself is untouched
    assert (filled[mask == 0].max(axis=1) >= 70).all()  # every corner pixel now holds wall (70-220)
    # Just outside the edge is what lies just inside it, mirrored: on the left, column 0 <- column 2.
    row = 100
    assert np.array_equal(filled[row, 0], image[row, 2]) or mask[row, 0] > 0
    assert (
        fill_invalid(image, None) is image
        and fill_invalid(image, np.full((200, 200), 255, np.uint8)) is image
    )
