"""Calibration recovers the KNOWN intrinsics of rendered board views, and the Undistorter straightens them.

The views are rendered by tests/calibration_helpers.py through each lens model at 320x240; the
figures each fit measured are printed (``pytest -s``) for the issue notes.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from bronchovo.cli import build_parser
from bronchovo.commands import calibrate as calibrate_verb
from shared.calibration import (
    Board,
    BoardDetector,
    Undistorter,
    View,
    calibrate,
    find_views,
    parse_board,
    read_images,
)
from shared.camera import Intrinsics
from shared.errors import ConfigError
from tests.calibration_helpers import render_board_views, write_views

BOARD = Board(9, 6, 3.0)
# A 4:3 scope of about 90 degrees across with strong barrel distortion (k1, k2 only) ...
PINHOLE = Intrinsics(320, 240, 280.0, 282.0, 161.3, 118.7, (-0.25, 0.08, 0.0, 0.0, 0.0))
# ... and a fisheye of about 125 degrees diagonally, as a bronchoscope's.
FISHEYE = Intrinsics(320, 240, 180.0, 181.0, 158.6, 121.2, (-0.03, 0.01, -0.004, 0.0), "fisheye")
# The fisheye's squares span few pixels unless the board is near.
DISTANCE = {"pinhole": (1.0, 1.8), "fisheye": (0.5, 1.1)}
VIEWS = 14


def detect_all(images: list[np.ndarray], board: Board) -> list[View]:
    detector = BoardDetector(board)
    views = [detector.detect(image, f"view{k}") for k, image in enumerate(images)]
    return [v for v in views if v is not None]


@pytest.fixture(scope="module", params=["pinhole", "fisheye"])
def camera_and_views(request) -> tuple[Intrinsics, list[View]]:
    truth = PINHOLE if request.param == "pinhole" else FISHEYE
    images = render_board_views(truth, BOARD, VIEWS, seed=1, distance_widths=DISTANCE[request.param])
    return truth, detect_all(images, BOARD)


def relative_errors(found: Intrinsics, truth: Intrinsics) -> dict[str, float]:
    return {k: (getattr(found, k) - getattr(truth, k)) / getattr(truth, k) for k in ("fx", "fy", "cx", "cy")}


def test_calibration_recovers_the_known_intrinsics(camera_and_views):
    truth, views = camera_and_views
    assert len(views) >= 10  # the detector finds the board in most rendered views
    result = calibrate(views, BOARD, truth.model)
    errors = relative_errors(result.intrinsics, truth)
    figures = ", ".join(f"{k} {100 * e:+.2f}%" for k, e in errors.items())
    rms, mean = result.rms_px, result.mean_error_px
    print(f"\n{truth.model}: {len(views)} views, RMS {rms:.3f} px, mean {mean:.3f} px, {figures}")
    assert all(abs(e) < 0.01 for e in errors.values()), errors
    assert result.mean_error_px < 0.3 and result.rms_px < 0.3
    assert result.intrinsics.model == truth.model
    assert len(result.intrinsics.dist) == (4 if truth.model == "fisheye" else 5)
    assert result.intrinsics.dist[0] == pytest.approx(truth.dist[0], abs=0.03)
    assert result.used == tuple(v.name for v in views) and result.rejected == ()
    assert len(result.per_view_error_px) == len(result.board_distance_mm) == len(views)


def test_outlier_views_and_corners_are_dropped_and_the_fit_repeated(camera_and_views):
    truth, views = camera_and_views
    rng = np.random.default_rng(0)
    bad_view = dataclasses.replace(views[0], image_points=views[0].image_points + rng.normal(0, 4, (54, 2)))
    slipped = views[1].image_points.copy()
    slipped[0] += 6.0  # one corner the detector misplaced
    bad_corner = dataclasses.replace(views[1], image_points=slipped)
    result = calibrate([bad_view, bad_corner, *views[2:]], BOARD, truth.model)
    assert result.rejected == (bad_view.name,) and bad_view.name not in result.used
    assert bad_corner.name in result.used and result.corners_rejected == 1
    assert result.mean_error_px < 0.3


def test_charuco_board_recovers_the_known_intrinsics():
    board = parse_board("7x5", 4.0, charuco=True, marker_mm=2.4)
    views = detect_all(render_board_views(PINHOLE, board, 16, seed=3, distance_widths=(0.8, 1.4)), board)
    assert len(views) >= 12 and all(len(v.image_points) >= 8 for v in views)
    result = calibrate(views, board, "pinhole")
    errors = relative_errors(result.intrinsics, PINHOLE)
    figures = ", ".join(f"{k} {100 * e:+.2f}%" for k, e in errors.items())
    rms, mean = result.rms_px, result.mean_error_px
    print(f"\ncharuco: {len(views)} views, RMS {rms:.3f} px, mean {mean:.3f} px, {figures}")
    # The focal lengths as tightly as a checkerboard's; the principal point less so: most ChArUco
    # views at 320x240 see part of the board (markers too small to read), and over seeds its error
    # spreads to about 1 %.
    assert abs(errors["fx"]) < 0.01 and abs(errors["fy"]) < 0.01, errors
    assert abs(errors["cx"]) < 0.02 and abs(errors["cy"]) < 0.02, errors
    assert result.mean_error_px < 0.3


def test_too_few_views_name_how_many_were_found(camera_and_views, tmp_path):
    truth, views = camera_and_views
    with pytest.raises(ConfigError, match="only 3 views"):
        calibrate(views[:3], BOARD, truth.model)
    images = render_board_views(PINHOLE, BOARD, 3, seed=4) + [np.full((240, 320, 3), 128, np.uint8)] * 2
    folder = write_views(tmp_path / "few", images)
    with pytest.raises(ConfigError, match=r"few: the board was found in only 3 of 5 images"):
        find_views(folder, BOARD)


def test_a_folder_without_a_board_is_named(tmp_path):
    rng = np.random.default_rng(0)
    folder = write_views(tmp_path / "no_board_here", [rng.integers(0, 255, (240, 320, 3), np.uint8)] * 3)
    with pytest.raises(ConfigError, match=r"no_board_here: no checkerboard 9x6 .* any of its 3 images"):
        find_views(folder, BOARD)
    with pytest.raises(ConfigError, match="no images"):
        find_views(tmp_path, BOARD)  # only a sub-folder in it
    with pytest.raises(ConfigError, match="missing.mp4"):
        find_views(tmp_path / "missing.mp4", BOARD)


def test_a_video_is_sampled_every_kth_frame_and_thinned_to_max_views(tmp_path):
    frames = render_board_views(PINHOLE, BOARD, 7, seed=5)
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (320, 240))
    for frame in frames:
        for _ in range(3):  # each pose held for three frames
            writer.write(frame)
    writer.release()
    names = [name for name, _ in read_images(path, every=3)]
    assert names == [f"board.avi#{3 * k}" for k in range(7)]
    detections = find_views(path, BOARD, every=3, max_views=5)
    assert detections.images == 7 and detections.found == 7 and len(detections.views) == 5
    assert detections.views[0].name == "board.avi#0" and detections.views[-1].name == "board.avi#18"


@pytest.mark.parametrize(
    ("text", "kwargs", "message"),
    [
        ("9-6", {}, r"--board '9-6': expected COLSxROWS inner corners"),
        ("9x", {}, r"--board '9x'"),
        ("1x6", {}, r"at least 2x2 inner corners"),
        ("9x6", {"square_mm": 0.0}, r"--square-mm 0.0"),
        ("9x6", {"charuco": True}, r"--marker-mm None"),
        ("9x6", {"charuco": True, "marker_mm": 2.0, "dictionary": "DICT_9X9"}, r"--dictionary 'DICT_9X9'"),
    ],
)
def test_bad_board_arguments_say_which_and_why(text, kwargs, message):
    square_mm = kwargs.pop("square_mm", 3.0)
    with pytest.raises(ConfigError, match=message):
        parse_board(text, square_mm, **kwargs)


def test_the_verb_stops_on_a_bad_board_with_a_config_error(tmp_path):
    # bronchovo.cli.main turns a ConfigError into one log line and exit status 78 (EXIT_CONFIG).
    args = build_parser().parse_args(
        ["calibrate", str(tmp_path), "--board", "nine", "--square-mm", "3", "--out", str(tmp_path / "k.json")]
    )
    with pytest.raises(ConfigError, match=r"--board 'nine': expected COLSxROWS inner corners, e.g. 9x6"):
        calibrate_verb.run(args)
    assert not (tmp_path / "k.json").exists()


# --- Undistorter ----------------------------------------------------------------------------------


@pytest.mark.parametrize("truth", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_undistorted_boards_are_straight_in_the_published_pinhole(truth):
    undistorter = Undistorter.for_intrinsics(truth)
    assert undistorter is not None
    pinhole = undistorter.intrinsics
    assert (pinhole.width, pinhole.height, pinhole.dist, pinhole.model) == (320, 240, (), "pinhole")
    detector = BoardDetector(BOARD)
    worst = {"raw": 0.0, "undistorted": 0.0}
    for image in render_board_views(truth, BOARD, 3, seed=6, distance_widths=DISTANCE[truth.model]):
        for kind, view, K in (
            ("raw", detector.detect(image), truth.K),
            ("undistorted", detector.detect(undistorter.apply(image)), pinhole.K),
        ):
            # A planar board through an ideal pinhole: PnP with K and no distortion explains every corner.
            _, rvec, tvec = cv2.solvePnP(view.object_points, view.image_points, K, None)
            projected, _ = cv2.projectPoints(view.object_points, rvec, tvec, K, None)
            error = float(np.linalg.norm(projected.reshape(-1, 2) - view.image_points, axis=1).max())
            worst[kind] = max(worst[kind], error)
    print(
        f"\n{truth.model} undistorted: worst corner {worst['undistorted']:.3f} px (raw {worst['raw']:.3f} px)"
    )
    assert worst["undistorted"] < 0.5 < worst["raw"]


@pytest.mark.parametrize("truth", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_the_undistorted_image_has_no_black_border(truth):
    undistorter = Undistorter(truth)
    map_x, map_y = undistorter.maps(320, 240)
    # Every output pixel samples inside the frame (to rounding), and the frame's far edges are reached.
    assert map_x.min() > -0.01 and map_x.max() < 319.01 and map_y.min() > -0.01 and map_y.max() < 239.01
    assert min(map_x.min(), map_y.min()) < 1.0
    white = undistorter.apply(np.full((240, 320, 3), 255, np.uint8))
    assert white.shape == (240, 320, 3) and white.min() == 255
    # A frame of another size gets its own maps and its own scaled pinhole.
    half = undistorter.apply(np.zeros((120, 160, 3), np.uint8))
    assert half.shape == (120, 160, 3)
    # Not exactly half: the border runs through the outermost pixel centres, half a pixel in.
    assert undistorter.intrinsics_for(160, 120).fx == pytest.approx(undistorter.intrinsics.fx / 2, rel=0.01)


def test_no_distortion_needs_no_undistorter():
    assert Undistorter.for_intrinsics(dataclasses.replace(PINHOLE, dist=())) is None
    assert Undistorter.for_intrinsics(dataclasses.replace(PINHOLE, dist=(0.0,) * 5)) is None
    assert Undistorter.for_intrinsics(dataclasses.replace(FISHEYE, dist=(0.0,) * 4)) is None


# --- Intrinsics.model -----------------------------------------------------------------------------


def test_intrinsics_json_round_trip_keeps_the_model(tmp_path):
    for intr in (PINHOLE, FISHEYE):
        assert Intrinsics.from_json(intr.to_json()) == intr
    path = tmp_path / "k.json"
    path.write_text('{"width": 320, "height": 240, "fx": 280, "fy": 282, "cx": 160, "cy": 120}')
    assert Intrinsics.load(path).model == "pinhole"  # files from before the field
    with pytest.raises(ConfigError, match="model 'kannala'"):
        Intrinsics.from_json(FISHEYE.to_json() | {"model": "kannala"})
    with pytest.raises(ConfigError, match="fisheye model takes 4 coefficients"):
        Intrinsics.from_json(FISHEYE.to_json() | {"dist": [0.1, 0.0, 0.0, 0.0, 0.0]})
    half = FISHEYE.scaled_to(160, 120)
    assert (half.dist, half.model, half.fx) == (FISHEYE.dist, "fisheye", 90.0)
