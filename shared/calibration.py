"""Camera calibration from views of a planar board, and undistortion to a pinhole image.

``bronchovo calibrate`` (``bronchovo/commands/calibrate.py``) reads a video or an image folder of a
checkerboard (or a ChArUco board) filmed through the bronchoscope, finds the board's inner corners
in each image, and fits OpenCV's standard (radial-tangential) or fisheye lens model. The source
service then undistorts every frame with :class:`Undistorter`, so that the later stages see a
pinhole image whose K is published with it.

Units: the board is in mm, images in px. Corner positions follow OpenCV: pixel centres are at
integer coordinates.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from shared.camera import LENS_MODELS, Intrinsics
from shared.errors import ConfigError
from shared.image_files import image_files

log = logging.getLogger(__name__)

# Fewer views than this leave the five-plus distortion coefficients and the extrinsics of every
# view poorly constrained; OpenCV itself accepts fewer and returns nonsense.
MIN_VIEWS = 5
# Beyond about 60 views the fit gains nothing and the fisheye solver slows down (it is
# quadratic in the views); a long video is thinned to this many, evenly spread in time.
DEFAULT_MAX_VIEWS = 60
# A video samples every k-th frame: at 25-30 fps, three to four frames a second differ enough.
DEFAULT_VIDEO_EVERY = 8
# A view whose mean reprojection error exceeds this many times the median (and 1 px) is a bad
# detection or a blurred frame: it is dropped and the fit repeated without it.
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_PX = 1.0
# A single corner is dropped above this many times the median corner error (and 1 px); a view
# left with fewer than MIN_CORNERS corners is dropped whole.
CORNER_OUTLIER_FACTOR = 5.0
MIN_CORNERS = 6
# ChArUco views see part of the board; fewer corners than this fit no homography worth using.
MIN_CHARUCO_CORNERS = 8
DEFAULT_DICTIONARY = "DICT_4X4_50"
_TERMINATION = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)


@dataclasses.dataclass(frozen=True)
class Board:
    """A planar calibration board. ``cols`` x ``rows`` count INNER corners (OpenCV's patternSize).

    A checkerboard of 10 x 7 squares has 9 x 6 inner corners. For ChArUco the board has
    ``cols + 1`` x ``rows + 1`` squares with markers of ``marker_mm`` in the white ones.
    """

    cols: int
    rows: int
    square_mm: float
    charuco: bool = False
    marker_mm: float | None = None
    dictionary: str = DEFAULT_DICTIONARY

    def object_points(self) -> np.ndarray:
        """(cols * rows, 3) float32 corner positions in mm on the board plane z = 0, row-major."""
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        xy = np.stack([i.ravel(), j.ravel()], axis=1) * self.square_mm
        return np.column_stack([xy, np.zeros(len(xy))]).astype(np.float32)

    def describe(self) -> str:
        kind = f"ChArUco {self.dictionary}, markers {self.marker_mm:g} mm" if self.charuco else "checkerboard"
        return f"{kind} {self.cols}x{self.rows} inner corners, {self.square_mm:g} mm squares"


def parse_board(
    text: str,
    square_mm: float,
    *,
    charuco: bool = False,
    marker_mm: float | None = None,
    dictionary: str = DEFAULT_DICTIONARY,
) -> Board:
    """``"9x6"`` and the square size -> a Board; a ConfigError naming the bad argument otherwise."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--board {text!r}: expected COLSxROWS inner corners, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise ConfigError(f"--board {text!r}: a board needs at least 2x2 inner corners")
    if cols == rows and not charuco:
        # A square checkerboard reads the same turned by 90 degrees: the corner order is ambiguous.
        log.warning("--board %s: a square checkerboard's corner order is ambiguous; prefer e.g. 9x6", text)
    if not (math.isfinite(square_mm) and square_mm > 0):
        raise ConfigError(f"--square-mm {square_mm}: must be a positive length in mm")
    if charuco:
        if marker_mm is None or not (0 < marker_mm < square_mm):
            raise ConfigError(f"--marker-mm {marker_mm}: ChArUco needs a marker size below --square-mm")
        _aruco_dictionary(dictionary)
    return Board(cols, rows, float(square_mm), charuco, marker_mm, dictionary)


def _aruco_dictionary(name: str):
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise ConfigError(f"--charuco: this OpenCV ({cv2.__version__}) has no cv2.aruco.CharucoDetector")
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ConfigError(f"--dictionary {name!r}: expected one of {', '.join(names)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def charuco_board(board: Board):
    """The ``cv2.aruco.CharucoBoard`` of a ChArUco Board (for detection and for printing one)."""
    if board.marker_mm is None:
        raise ConfigError("--marker-mm: a ChArUco board needs a marker size")
    return cv2.aruco.CharucoBoard(
        (board.cols + 1, board.rows + 1),
        board.square_mm,
        board.marker_mm,
        _aruco_dictionary(board.dictionary),
    )


# --- reading ------------------------------------------------------------------------------------


def read_images(path: str | Path, every: int | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """(name, BGR image) of a video's every ``every``-th frame, or of a folder's images in name order.

    ``every`` defaults to DEFAULT_VIDEO_EVERY for a video and to 1 for a folder (whose images the
    user chose one by one).
    """
    path = Path(path)
    if every is not None and every < 1:
        raise ConfigError(f"--every {every}: must be 1 or more")
    if path.is_dir():
        return _folder_images(image_files(path)[:: every or 1])
    if not path.is_file():
        raise ConfigError(f"calibration video or folder not found: {path}")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ConfigError(f"cannot open {path} as a video")
    return _video_frames(capture, path.name, every or DEFAULT_VIDEO_EVERY)


def _folder_images(files: list[Path]) -> Iterator[tuple[str, np.ndarray]]:
    for file in files:
        image = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("skipping %s: not a readable image", file)
            continue
        yield file.name, image


def _video_frames(capture: cv2.VideoCapture, name: str, every: int) -> Iterator[tuple[str, np.ndarray]]:
    try:
        index = 0
        while True:
            # grab() skips a frame without converting it; only the sampled ones are retrieved.
            if not capture.grab():
                return
            if index % every == 0:
                ok, image = capture.retrieve()
                if ok:
                    yield f"{name}#{index}", image
            index += 1
    finally:
        capture.release()


# --- detection ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class View:
    """The board's corners found in one image: pixels and the matching board points in mm."""

    name: str
    width: int
    height: int
    image_points: np.ndarray  # (N, 2) float32 px
    object_points: np.ndarray  # (N, 3) float32 mm, z = 0


class BoardDetector:
    """Finds a Board's inner corners in an image, to sub-pixel accuracy."""

    def __init__(self, board: Board) -> None:
        self.board = board
        self._charuco = None
        if board.charuco:
            self._charuco_board = charuco_board(board)
            self._charuco = cv2.aruco.CharucoDetector(self._charuco_board)

    def detect(self, image_bgr: np.ndarray, name: str = "") -> View | None:
        gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
        height, width = gray.shape[:2]
        found = self._detect_charuco(gray) if self._charuco is not None else self._detect_checkerboard(gray)
        if found is None:
            return None
        image_points, object_points = found
        return View(name, width, height, image_points, object_points)

    def _detect_checkerboard(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        size = (self.board.cols, self.board.rows)
        # The sector-based detector is both more accurate and more tolerant of the strong barrel
        # distortion of a bronchoscope than the classic one; the classic one is the fallback for the
        # images it misses (low contrast, small board).
        ok, corners = cv2.findChessboardCornersSB(
            gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY
        )
        if not ok:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            ok, corners = cv2.findChessboardCorners(gray, size, flags=flags)
            if not ok:
                return None
        corners = _refine_grid(gray, corners.reshape(self.board.rows, self.board.cols, 2))
        return corners.reshape(-1, 2).astype(np.float32), self.board.object_points()

    def _detect_charuco(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        assert self._charuco is not None  # detect() calls this only for a ChArUco board
        corners, ids, markers, _ = self._charuco.detectBoard(gray)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        # No second cornerSubPix here: the detector already refines each corner with a window it
        # sizes to the nearest marker, and a larger window reaches into the markers and drags it.
        object_points, image_points = self._charuco_board.matchImagePoints(corners, ids)
        return image_points.reshape(-1, 2).astype(np.float32), object_points.reshape(-1, 3).astype(np.float32)


def _refine_grid(gray: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """cornerSubPix on a (rows, cols, 2) corner grid, with the largest window that holds one corner.

    On rendered boards it takes the detector's mean error from 0.12 to 0.08 px and its worst from
    1.5 to 0.5 px. One window for the whole grid, sized by the grid's smallest spacing, does better
    than a window per corner: a corner's own neighbours say little of how near the next edge of a
    foreshortened square is.
    """
    down = np.linalg.norm(np.diff(grid, axis=0), axis=2).min()
    across = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    half = int(np.clip(np.floor(0.4 * min(down, across)), 2, 10))
    points = grid.reshape(-1, 1, 2).astype(np.float32)
    return cv2.cornerSubPix(gray, points, (half, half), (-1, -1), _TERMINATION)


@dataclasses.dataclass(frozen=True)
class Detections:
    """What a video or folder gave: the views with a board and the images without one."""

    source: str
    images: int  # images read (sampled frames of a video)
    views: tuple[View, ...]  # with a board, at most max_views of them
    found: int  # images with a board, before thinning to max_views
    without_board: tuple[str, ...]


def find_views(
    path: str | Path,
    board: Board,
    every: int | None = None,
    max_views: int = DEFAULT_MAX_VIEWS,
) -> Detections:
    """The board's views in a video or folder, thinned evenly to ``max_views``.

    A ConfigError names the path when it holds no image with the board, fewer than MIN_VIEWS, or
    images of different sizes.
    """
    if max_views < MIN_VIEWS:
        raise ConfigError(f"--max-views {max_views}: at least {MIN_VIEWS} views are needed")
    detector = BoardDetector(board)
    views: list[View] = []
    missing: list[str] = []
    size: tuple[int, int] | None = None
    for name, image in read_images(path, every):
        if size is None:
            size = (image.shape[1], image.shape[0])
        elif (image.shape[1], image.shape[0]) != size:
            raise ConfigError(
                f"{path}: {name} is {image.shape[1]}x{image.shape[0]}, the first image {size[0]}x{size[1]}; "
                "calibrate images of one size"
            )
        view = detector.detect(image, name)
        if view is None:
            missing.append(name)
        else:
            views.append(view)
    images = len(views) + len(missing)
    if not views:
        raise ConfigError(f"{path}: no {board.describe()} found in any of its {images} images")
    if len(views) < MIN_VIEWS:
        raise ConfigError(
            f"{path}: the board was found in only {len(views)} of {images} images; "
            f"at least {MIN_VIEWS} views are needed"
        )
    found = len(views)
    if found > max_views:
        # Evenly spread in time: neighbouring video frames see nearly the same pose.
        keep = np.unique(np.linspace(0, found - 1, max_views).round().astype(int))
        views = [views[k] for k in keep]
    return Detections(str(path), images, tuple(views), found, tuple(missing))


# --- calibration --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """The fitted intrinsics and how well they explain the corners."""

    intrinsics: Intrinsics
    rms_px: float  # OpenCV's RMS reprojection error over every corner of the used views
    mean_error_px: float  # the mean over used views of each view's mean corner error
    used: tuple[str, ...]  # the views of the final fit
    per_view_error_px: tuple[float, ...]  # aligned with ``used``
    rejected: tuple[str, ...]  # views dropped as outliers of a first fit
    corners_rejected: int  # single corners dropped as outliers of a first fit, in the used views
    board_distance_mm: tuple[float, ...]  # the board's centre from the camera, per used view
    coverage: float  # the fraction of an 8x8 grid over the image that some corner falls in


def calibrate(views: Sequence[View], board: Board, model: str = "pinhole") -> CalibrationResult:
    """Fit ``model`` ("pinhole": k1 k2 p1 p2 k3, or "fisheye": k1..k4) to the views' corners.

    A first fit flags views far worse than the median (bad detections, motion blur) and single
    corners far worse than the median corner; they are dropped and the fit repeated once, as long
    as MIN_VIEWS remain.
    """
    if model not in LENS_MODELS:
        raise ConfigError(f"--model {model!r}: expected one of {', '.join(LENS_MODELS)}")
    views = list(views)
    if len(views) < MIN_VIEWS:
        raise ConfigError(
            f"only {len(views)} views with the board were found; at least {MIN_VIEWS} are needed"
        )
    sizes = {(v.width, v.height) for v in views}
    if len(sizes) != 1:
        raise ConfigError(f"views of different image sizes: {sorted(sizes)}")
    fit = _fit(views, model)
    cleaned, rejected, corners = _drop_outliers(views, fit)
    if (rejected or corners) and len(cleaned) >= MIN_VIEWS:
        log.info(
            "refitting without %d outlier corners and %d outlier views %s",
            corners,
            len(rejected),
            ", ".join(rejected),
        )
        views, fit = cleaned, _fit(cleaned, model)
    else:
        rejected, corners = (), 0
    per_view = [float(e.mean()) for e in fit.corner_errors]
    return CalibrationResult(
        intrinsics=fit.intrinsics,
        rms_px=fit.rms,
        mean_error_px=float(np.mean(per_view)),
        used=tuple(v.name for v in views),
        per_view_error_px=tuple(per_view),
        rejected=rejected,
        corners_rejected=corners,
        board_distance_mm=fit.distances,
        coverage=_coverage(views),
    )


def _drop_outliers(views: list[View], fit: _Fit) -> tuple[list[View], tuple[str, ...], int]:
    """The views without their outlier corners, less the outlier views; the names dropped; corners dropped.

    A corner is an outlier when its error is far above the typical corner's (a detector that
    slipped on a tiny, foreshortened square), a view when its mean error is far above the typical
    view's (a wrong detection, motion blur, a board that bent).
    """
    all_errors = np.concatenate(fit.corner_errors)
    corner_limit = max(CORNER_OUTLIER_FACTOR * float(np.median(all_errors)), OUTLIER_FLOOR_PX)
    view_limit = max(
        OUTLIER_FACTOR * float(np.median([e.mean() for e in fit.corner_errors])), OUTLIER_FLOOR_PX
    )
    kept: list[View] = []
    rejected: list[str] = []
    corners = 0
    for view, errors in zip(views, fit.corner_errors, strict=True):
        good = errors <= corner_limit
        if errors.mean() > view_limit or good.sum() < MIN_CORNERS:
            rejected.append(view.name)
            continue
        corners += int((~good).sum())
        kept.append(
            dataclasses.replace(
                view, image_points=view.image_points[good], object_points=view.object_points[good]
            )
        )
    return kept, tuple(rejected), corners


@dataclasses.dataclass(frozen=True)
class _Fit:
    intrinsics: Intrinsics
    rms: float
    corner_errors: list[np.ndarray]  # per view: each corner's reprojection error in px
    distances: tuple[float, ...]


def _fit(views: list[View], model: str) -> _Fit:
    width, height = views[0].width, views[0].height
    if model == "fisheye":
        # cv2.fisheye wants (N, 1, 3) / (N, 1, 2) float64 per view.
        object_points = [v.object_points.reshape(-1, 1, 3).astype(np.float64) for v in views]
        image_points = [v.image_points.reshape(-1, 1, 2).astype(np.float64) for v in views]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        try:
            # K and D None: OpenCV allocates them; its stubs do not allow None there.
            rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(  # type: ignore[call-overload]
                object_points, image_points, (width, height), None, None, flags=flags, criteria=_TERMINATION
            )
        except cv2.error as exc:
            reason = str(exc).strip().splitlines()[-1]
            raise ConfigError(
                f"the fisheye fit failed on these views (try --model pinhole): {reason}"
            ) from None
        dist = D.ravel()
    else:
        # calibrateCamera wants float32 (N, 3) / (N, 2) per view.
        object_points = [np.asarray(v.object_points, dtype=np.float32) for v in views]
        image_points = [np.asarray(v.image_points, dtype=np.float32) for v in views]
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera(
            object_points, image_points, (width, height), None, None, criteria=_TERMINATION
        )
        dist = D.ravel()
    intrinsics = Intrinsics(
        width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
        tuple(float(d) for d in dist), model,
    )  # fmt: skip
    corner_errors = [
        np.linalg.norm(project(v.object_points, rvec, tvec, intrinsics) - v.image_points, axis=1)
        for v, rvec, tvec in zip(views, rvecs, tvecs, strict=True)
    ]
    distances = tuple(
        float(np.linalg.norm(cv2.Rodrigues(rvec)[0] @ v.object_points.mean(axis=0) + np.ravel(tvec)))
        for v, rvec, tvec in zip(views, rvecs, tvecs, strict=True)
    )
    return _Fit(intrinsics, float(rms), corner_errors, distances)


def project(points_mm: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) board points seen from pose (rvec, tvec) -> (N, 2) pixels through the lens model."""
    K, D = intrinsics.K, np.asarray(intrinsics.dist, dtype=np.float64)
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3, 1)
    tvec = np.asarray(tvec, dtype=np.float64).reshape(3, 1)
    if intrinsics.model == "fisheye":
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 1, 3)
        pixels, _ = cv2.fisheye.projectPoints(pts, rvec, tvec, K, D if D.size else np.zeros(4))
    else:
        pixels, _ = cv2.projectPoints(np.asarray(points_mm, dtype=np.float64), rvec, tvec, K, D)
    return pixels.reshape(-1, 2)


def _coverage(views: Iterable[View], cells: int = 8) -> float:
    """How much of the image the corners reach: distortion is only measured where corners were."""
    hit = np.zeros((cells, cells), dtype=bool)
    for v in views:
        col = np.clip((v.image_points[:, 0] / v.width * cells).astype(int), 0, cells - 1)
        row = np.clip((v.image_points[:, 1] / v.height * cells).astype(int), 0, cells - 1)
        hit[row, col] = True
    return float(hit.mean())


# --- undistortion -------------------------------------------------------------------------------


def undistort_normalised(pixels: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 2) ideal normalised coordinates (x/z, y/z), iterated to 1e-10."""
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    K, D = intrinsics.K, np.asarray(intrinsics.dist, dtype=np.float64)
    if intrinsics.model == "fisheye":
        out = cv2.fisheye.undistortPoints(pts, K, D, criteria=_TERMINATION)
    else:
        # undistortPoints' default 5 iterations leave tenths of a pixel at a strong lens's edge.
        # R and P None (identity, normalised output) are valid in OpenCV; its stubs do not allow None.
        out = cv2.undistortPointsIter(pts, K, D, None, None, _TERMINATION)  # type: ignore[call-overload]
    return out.reshape(-1, 2)


class Undistorter:
    """Remaps distorted frames to a pinhole image of the same size.

    The new camera matrix is chosen so that the undistorted image has NO black border: it is the
    largest view, with the original pixel aspect ratio, that lies wholly inside the lens's field.
    The whole-field alternative (alpha = 1) was rejected because (1) a ~120 degree bronchoscope's
    periphery, stretched onto a pinhole plane, takes most of the image and shrinks the centre where
    the lumens are; (2) a fixed black border has edges that never move, which the VO's features
    latch onto and read as zero motion; and (3) the detector and depth networks were trained on
    full-frame simulated images. What is lost is the extreme periphery, where the lens resolves
    least and distortion is largest.
    """

    def __init__(self, intrinsics: Intrinsics) -> None:
        self.source = intrinsics
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._fixed: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._targets: dict[tuple[int, int], Intrinsics] = {}

    @classmethod
    def for_intrinsics(cls, intrinsics: Intrinsics) -> Undistorter | None:
        """An Undistorter, or None when the intrinsics have no distortion (nothing to do)."""
        if not any(intrinsics.dist):
            return None
        return cls(intrinsics)

    @property
    def intrinsics(self) -> Intrinsics:
        """The pinhole intrinsics of the undistorted image, at the calibration's size."""
        return self.intrinsics_for(self.source.width, self.source.height)

    def intrinsics_for(self, width: int, height: int) -> Intrinsics:
        """The undistorted image's pinhole intrinsics for frames of ``width`` x ``height``."""
        key = (width, height)
        if key not in self._targets:
            self._targets[key] = _no_border_pinhole(self._source_at(width, height))
        return self._targets[key]

    def maps(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Float32 (map_x, map_y): where in the distorted frame each undistorted pixel samples."""
        key = (width, height)
        if key not in self._maps:
            source, target = self._source_at(width, height), self.intrinsics_for(width, height)
            D = np.asarray(source.dist, dtype=np.float64)
            if source.model == "fisheye":
                self._maps[key] = cv2.fisheye.initUndistortRectifyMap(
                    source.K, D, np.eye(3), target.K, key, cv2.CV_32FC1
                )
            else:
                self._maps[key] = cv2.initUndistortRectifyMap(source.K, D, None, target.K, key, cv2.CV_32FC1)
        return self._maps[key]

    def apply(self, image_bgr: np.ndarray) -> np.ndarray:
        """The undistorted image, same size; the maps are built on the first frame of each size."""
        height, width = image_bgr.shape[:2]
        key = (width, height)
        if key not in self._fixed:
            # Fixed-point maps (1/32 px): half the memory of float ones and a little faster, under
            # 1 ms per 480x480 BGR frame on one core.
            self._fixed[key] = cv2.convertMaps(*self.maps(width, height), cv2.CV_16SC2)
        map1, map2 = self._fixed[key]
        # Replicating the edge rather than filling black covers the sub-pixel rounding at the border.
        return cv2.remap(image_bgr, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _source_at(self, width: int, height: int) -> Intrinsics:
        if (width, height) == (self.source.width, self.source.height):
            return self.source
        return self.source.scaled_to(width, height)


def _no_border_pinhole(source: Intrinsics) -> Intrinsics:
    """The pinhole intrinsics, same size and fx/fy ratio, whose image lies wholly inside ``source``'s.

    The distorted frame's border, undistorted, bounds the region a pinhole image can see; the
    largest axis-aligned rectangle inside it spans from the innermost point of each edge. The
    pinhole image is scaled so that the rectangle covers it in both directions (one direction is
    then cropped further: square pixels are kept) and centred on it.
    """
    w, h = source.width, source.height
    u, v = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    left = undistort_normalised(np.column_stack([np.zeros(h), v]), source)
    right = undistort_normalised(np.column_stack([np.full(h, w - 1.0), v]), source)
    top = undistort_normalised(np.column_stack([u, np.zeros(w)]), source)
    bottom = undistort_normalised(np.column_stack([u, np.full(w, h - 1.0)]), source)
    x_lo, x_hi = left[:, 0].max(), right[:, 0].min()
    y_lo, y_hi = top[:, 1].max(), bottom[:, 1].min()
    if not (np.isfinite([x_lo, x_hi, y_lo, y_hi]).all() and x_hi > x_lo and y_hi > y_lo):
        raise ConfigError("intrinsics: the distortion coefficients fold the image; recalibrate")
    scale = max((w - 1) / (source.fx * (x_hi - x_lo)), (h - 1) / (source.fy * (y_hi - y_lo)))
    fx, fy = scale * source.fx, scale * source.fy
    cx = (w - 1) / 2 - fx * (x_lo + x_hi) / 2
    cy = (h - 1) / 2 - fy * (y_lo + y_hi) / 2
    return Intrinsics(w, h, float(fx), float(fy), float(cx), float(cy))
