"""Rendered views of a calibration board through a camera of KNOWN intrinsics and distortion.

Rendering is by inverse mapping, so the images follow the lens model exactly: each (sub-)pixel is
undistorted to a normalised ray, the ray is intersected with the board plane, and the board's
pattern is sampled there. Supersampling (``supersample`` x ``supersample`` rays per pixel,
averaged) anti-aliases the edges, as a real sensor integrates over its pixel. The calibration
tests fit these images and compare what they recover with the intrinsics that made them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from shared.calibration import Board, charuco_board, project, undistort_normalised
from shared.camera import Intrinsics

BLACK, WHITE, BACKGROUND = 0.1, 0.9, 0.55  # grey levels in [0, 1]
CHARUCO_PX_PER_MM = 40  # resolution of the ChArUco texture the renderer samples

# A pattern: board-plane coordinates (x_mm, y_mm) arrays -> grey level in [0, 1].
Pattern = Callable[[np.ndarray, np.ndarray], np.ndarray]


def checker_pattern(board: Board) -> Pattern:
    """Black and white squares; inner corner (i, j) at (i, j) * square_mm, one white square around."""
    s = board.square_mm

    def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        on_board = (x >= -s) & (x < board.cols * s) & (y >= -s) & (y < board.rows * s)
        black = (np.floor(x / s).astype(np.int64) + np.floor(y / s).astype(np.int64)) % 2 == 0
        margin = (x >= -2 * s) & (x < (board.cols + 1) * s) & (y >= -2 * s) & (y < (board.rows + 1) * s)
        out = np.where(margin, WHITE, BACKGROUND)
        return np.where(on_board, np.where(black, BLACK, WHITE), out)

    return pattern


def charuco_pattern(board: Board) -> Pattern:
    """OpenCV's own drawing of the ChArUco board, shifted so that inner corner (0, 0) is at the origin."""
    squares = (board.cols + 1, board.rows + 1)
    size = (
        round(squares[0] * board.square_mm * CHARUCO_PX_PER_MM),
        round(squares[1] * board.square_mm * CHARUCO_PX_PER_MM),
    )
    texture = charuco_board(board).generateImage(size, marginSize=0, borderBits=1).astype(np.float64) / 255.0
    texture = BLACK + (WHITE - BLACK) * texture
    s = board.square_mm

    def pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = np.floor((x + s) * CHARUCO_PX_PER_MM).astype(np.int64)
        row = np.floor((y + s) * CHARUCO_PX_PER_MM).astype(np.int64)
        inside = (col >= 0) & (col < size[0]) & (row >= 0) & (row < size[1])
        margin = (x >= -2 * s) & (x < (board.cols + 1) * s) & (y >= -2 * s) & (y < (board.rows + 1) * s)
        value = texture[np.clip(row, 0, size[1] - 1), np.clip(col, 0, size[0] - 1)]
        return np.where(inside, value, np.where(margin, WHITE, BACKGROUND))

    return pattern


def _sample_rays(intrinsics: Intrinsics, supersample: int) -> np.ndarray:
    """(H * n, W * n, 3) normalised rays (x, y, 1) of each sub-pixel centre, row-major."""
    n, w, h = supersample, intrinsics.width, intrinsics.height
    u = (np.arange(w * n) + 0.5) / n - 0.5
    v = (np.arange(h * n) + 0.5) / n - 0.5
    uu, vv = np.meshgrid(u, v)
    xy = undistort_normalised(np.column_stack([uu.ravel(), vv.ravel()]), intrinsics)
    return np.column_stack([xy, np.ones(len(xy))]).reshape(h * n, w * n, 3)


def render_view(
    intrinsics: Intrinsics,
    pattern: Pattern,
    R_cam_board: np.ndarray,
    t_cam_board: np.ndarray,
    supersample: int = 3,
    noise: float = 1.0,
    seed: int = 0,
    rays: np.ndarray | None = None,
) -> np.ndarray:
    """The BGR uint8 image of the board plane z = 0 at pose (R, t): X_cam = R X_board + t."""
    rays = _sample_rays(intrinsics, supersample) if rays is None else rays
    normal = R_cam_board[:, 2]
    # The ray lambda * d meets the plane where normal . (lambda d - t) = 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (normal @ t_cam_board) / (rays @ normal)
    board_xyz = (rays * lam[..., None] - t_cam_board) @ R_cam_board  # R^T (X - t), row-wise
    grey = pattern(board_xyz[..., 0], board_xyz[..., 1])
    grey = np.where(np.isfinite(lam) & (lam > 0), grey, BACKGROUND)
    n = supersample
    grey = grey.reshape(intrinsics.height, n, intrinsics.width, n).mean(axis=(1, 3))
    grey = grey * 255 + np.random.default_rng(seed).normal(0, noise, grey.shape)
    return cv2.cvtColor(np.clip(grey, 0, 255).round().astype(np.uint8), cv2.COLOR_GRAY2BGR)


def board_poses(
    intrinsics: Intrinsics,
    board: Board,
    n: int,
    seed: int = 0,
    distance_widths: tuple[float, float] = (1.0, 1.8),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` varied poses (R_cam_board, t_cam_board) whose whole board, margin included, is in view.

    ``distance_widths`` is the board's distance in board widths. The board's centre is aimed at pixels spread
    over the image and it is tilted up to 40 degrees, so that corners reach the image's edges,
    where the distortion shows.
    """
    rng = np.random.default_rng(seed)
    s = board.square_mm
    centre = np.array([(board.cols - 1) * s / 2, (board.rows - 1) * s / 2, 0.0])
    outline = np.array(
        [[x, y, 0.0] for x in (-2 * s, (board.cols + 1) * s) for y in (-2 * s, (board.rows + 1) * s)]
        + [
            [x, y, 0.0]
            for x in np.linspace(-2 * s, (board.cols + 1) * s, 9)
            for y in (-2 * s, (board.rows + 1) * s)
        ]
        + [
            [x, y, 0.0]
            for y in np.linspace(-2 * s, (board.rows + 1) * s, 9)
            for x in (-2 * s, (board.cols + 1) * s)
        ]
    )
    width_mm = (board.cols + 3) * s
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    while len(poses) < n:
        aim = rng.uniform([0.15, 0.15], [0.85, 0.85]) * [intrinsics.width, intrinsics.height]
        ray = np.append(undistort_normalised(aim[None], intrinsics)[0], 1.0)
        distance = rng.uniform(*distance_widths) * width_mm
        tilt = Rotation.from_euler("xyz", [*rng.uniform(-40, 40, 2), rng.uniform(-25, 25)], degrees=True)
        R = tilt.as_matrix()
        t = ray / np.linalg.norm(ray) * distance - R @ centre
        cam = outline @ R.T + t
        if (cam[:, 2] <= 0.1 * width_mm).any():
            continue
        pixels = project(outline, cv2.Rodrigues(R)[0], t, intrinsics)
        margin = 2
        if (pixels.min(axis=0) >= margin).all() and (
            pixels.max(axis=0) <= [intrinsics.width - 1 - margin, intrinsics.height - 1 - margin]
        ).all():
            poses.append((R, t))
    return poses


def render_board_views(
    intrinsics: Intrinsics,
    board: Board,
    n: int = 16,
    seed: int = 0,
    supersample: int = 3,
    distance_widths: tuple[float, float] = (1.0, 1.8),
) -> list[np.ndarray]:
    """``n`` BGR images of ``board`` (checkerboard or ChArUco) through ``intrinsics``.

    ``distance_widths`` is as for :func:`board_poses`: a wide fisheye wants the board
    nearer (about 0.5 to 1.1) for its squares to span enough pixels.
    """
    pattern = charuco_pattern(board) if board.charuco else checker_pattern(board)
    rays = _sample_rays(intrinsics, supersample)
    return [
        render_view(intrinsics, pattern, R, t, supersample, seed=seed + k, rays=rays)
        for k, (R, t) in enumerate(board_poses(intrinsics, board, n, seed, distance_widths))
    ]


def write_views(folder: Path, images: list[np.ndarray]) -> Path:
    """The images as ``view_000.png``, ... in ``folder`` (made if missing)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images):
        cv2.imwrite(str(folder / f"view_{k:03d}.png"), image)
    return folder
