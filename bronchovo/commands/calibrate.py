"""``bronchovo calibrate``: the bronchoscope's intrinsics from a video or folder of a calibration board.

It prints what it measured and writes the intrinsics JSON that the source's ``--intrinsics`` reads
(``shared.camera.Intrinsics.load``); the fit itself is ``shared.calibration``. docs/calibration.md
says how to record the board and how to read the figures.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from shared.calibration import (
    DEFAULT_DICTIONARY,
    DEFAULT_MAX_VIEWS,
    DEFAULT_VIDEO_EVERY,
    CalibrationResult,
    Detections,
    calibrate,
    find_views,
    parse_board,
)
from shared.camera import LENS_MODELS
from shared.errors import ConfigError

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="camera intrinsics and lens distortion from a video or image folder of a calibration board",
        description="Fit the bronchoscope's intrinsics to a board filmed through it (docs/calibration.md).",
    )
    p.add_argument("source", metavar="VIDEO|DIR", help="a video file, or a folder of images, of the board")
    p.add_argument(
        "--board",
        required=True,
        metavar="COLSxROWS",
        help="the board's INNER corners across x down (OpenCV's patternSize): a board of 10x7 squares is 9x6",
    )
    p.add_argument("--square-mm", type=float, required=True, metavar="S", help="side of one square in mm")
    p.add_argument("--out", required=True, metavar="FILE", help="the intrinsics JSON to write")
    p.add_argument(
        "--model",
        choices=LENS_MODELS,
        default="pinhole",
        help="OpenCV's standard model (k1 k2 p1 p2 k3) or its fisheye model (k1..k4, often better beyond "
        "~100 deg); default %(default)s",
    )
    p.add_argument(
        "--every",
        type=int,
        default=None,
        metavar="K",
        help=f"use every K-th frame or image (default: {DEFAULT_VIDEO_EVERY} for a video, 1 for a folder)",
    )
    p.add_argument(
        "--max-views",
        type=int,
        default=DEFAULT_MAX_VIEWS,
        metavar="N",
        help="fit at most N views, evenly spread over the video; default %(default)s",
    )
    p.add_argument("--charuco", action="store_true", help="the board is ChArUco (needs --marker-mm)")
    p.add_argument("--marker-mm", type=float, default=None, help="with --charuco: side of one marker in mm")
    p.add_argument(
        "--dictionary",
        default=DEFAULT_DICTIONARY,
        help="with --charuco: the ArUco dictionary; default %(default)s",
    )


def run(args) -> int:
    board = parse_board(
        args.board, args.square_mm, charuco=args.charuco, marker_mm=args.marker_mm, dictionary=args.dictionary
    )
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: folder {out.parent} does not exist")
    detections = find_views(args.source, board, args.every, args.max_views)
    result = calibrate(detections.views, board, args.model)
    print(report(detections, result, board.describe(), args.model))
    out.write_text(json.dumps(intrinsics_json(detections, result, board.describe()), indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def report(detections: Detections, result: CalibrationResult, board: str, model: str) -> str:
    """The figures a user checks before trusting the calibration, one per line."""
    intr = result.intrinsics
    counts = (
        f"views: {detections.images} images read, board found in {detections.found}, "
        f"{len(detections.views)} fitted, {len(result.used)} used, "
        f"{len(result.rejected)} rejected as outliers, and {result.corners_rejected} single corners"
    )
    errors = (
        f"model {model}: RMS reprojection error {result.rms_px:.3f} px, mean per-view error "
        f"{result.mean_error_px:.3f} px (worst view {max(result.per_view_error_px):.3f} px)"
    )
    K = f"fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f} px"
    size = f"{intr.width}x{intr.height}"
    near, far = min(result.board_distance_mm), max(result.board_distance_mm)
    lines = [
        f"{detections.source}: {board}",
        counts,
        errors,
        f"{K} at {size}",
        "dist " + " ".join(f"{d:.5f}" for d in intr.dist),
        f"board {near:.1f} to {far:.1f} mm from the camera; "
        f"corners reach {100 * result.coverage:.0f}% of the image",
    ]
    if result.rejected:
        lines.append("rejected: " + ", ".join(result.rejected))
    if result.coverage < 0.5:
        lines.append(
            "warning: the corners cover little of the image; add views with the board near the edges"
        )
    return "\n".join(lines)


def intrinsics_json(detections: Detections, result: CalibrationResult, board: str) -> dict:
    """``Intrinsics.to_json`` and a ``calibration`` record of how it was made, which ``load`` ignores."""
    return result.intrinsics.to_json() | {
        "calibration": {
            "source": detections.source,
            "board": board,
            "images": detections.images,
            "views_found": detections.found,
            "views_used": list(result.used),
            "views_rejected": list(result.rejected),
            "corners_rejected": result.corners_rejected,
            "rms_px": result.rms_px,
            "mean_error_px": result.mean_error_px,
            "coverage": result.coverage,
        }
    }
