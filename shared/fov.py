"""The valid image region of a video processor's frame: the field of view, and the overlays on it.

A bronchoscope's image reaches the PC inside a circular or octagonal field of view on black, with
burnt-in text (patient ID, a clock, settings) beside or on it. Every stage must ignore what is not
the scope's image: black corners are "deep" to a depth network and dark to the heading, and a static
mask edge or a line of text gives features that never move to the VO and the looming cue.

Three pure pieces, numpy and OpenCV only: :func:`detect_field_of_view`, :class:`OverlayFinder` and
:func:`field_of_view_from_file`. Masks are uint8, 255 where the pixel is valid image, 0 elsewhere;
boxes are ``(x, y, w, h)`` in pixels of the image they were found in.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import cv2
import numpy as np

from shared.errors import ConfigError

# A pixel brighter than the black level by this much was lit at some time: the processor's black is
# a few grey levels of noise, the darkest lumen of a moving scope lights above it within a second.
LIT_ABOVE_BLACK = 14
# The text of a processor is a separate component from the field of view, but it may touch it by a
# stroke or two: opened with this kernel (px, at 576 lines) before the largest component is taken.
OPEN_PX_AT_576 = 5
# A region smaller than this share of the frame is not a field of view (a blank frame, a test card).
MIN_AREA_SHARE = 0.05


@dataclasses.dataclass(frozen=True)
class FieldOfView:
    """The valid region of one frame size: its mask and the box that crops it."""

    mask: np.ndarray  # uint8 (H, W) of the frame it was found in, 255 inside
    polygon: np.ndarray  # (N, 2) float, the region's outline (its convex hull), px

    @property
    def size(self) -> tuple[int, int]:
        return self.mask.shape[1], self.mask.shape[0]

    # Both are read for every frame the source prepares: worked out once from the mask (frozen).
    @functools.cached_property
    def bbox_xywh(self) -> tuple[int, int, int, int]:
        x, y, w, h = cv2.boundingRect((self.mask > 0).astype(np.uint8))
        return int(x), int(y), int(w), int(h)

    @functools.cached_property
    def is_whole_frame(self) -> bool:
        return bool((self.mask > 0).all())

    @classmethod
    def whole(cls, width: int, height: int) -> FieldOfView:
        poly = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
        return cls(np.full((height, width), 255, np.uint8), poly)

    @classmethod
    def from_polygon(cls, polygon: np.ndarray, width: int, height: int) -> FieldOfView:
        poly = np.asarray(polygon, np.float64).reshape(-1, 2)
        mask = np.zeros((height, width), np.uint8)
        cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 255)
        return cls(mask, poly)

    def cropped(self, x: int, y: int, w: int, h: int) -> FieldOfView:
        return FieldOfView(self.mask[y : y + h, x : x + w].copy(), self.polygon - np.array([x, y], float))


def black_level(gray: np.ndarray) -> float:
    """The processor's black: the frame's darkest decile (the mask is at least a tenth of any layout
    with a field of view; a frame without one reads its darkest image pixels, which is no harm)."""
    return float(np.percentile(gray[::4, ::4], 10))  # a sixteenth of the pixels says the same


def detect_field_of_view(frames_bgr: list[np.ndarray]) -> FieldOfView:
    """The field of view common to ``frames_bgr`` (all of one size): the whole frame when no region
    stands out on black (a plain camera image), else the convex region of the scope's image.

    The per-pixel maximum over frames lights up every part of the image that was ever bright, so a
    dark lumen touching the edge in one frame does not cut a notch into the region (the scope
    moves; its lumens move with it). A field of view is convex (a circle, an octagon, a
    rectangle), so the region is the convex hull of the largest bright component: what a lumen
    that never moved still leaves open at the edge, the hull closes, and text beside the region, a
    separate component, is left out.
    """
    if not frames_bgr:
        raise ValueError("detect_field_of_view needs at least one frame")
    height, width = frames_bgr[0].shape[:2]
    grays = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) if f.ndim == 3 else f for f in frames_bgr]
    if any(g.shape != (height, width) for g in grays):
        raise ValueError("detect_field_of_view: frames of different sizes")
    lit_max = np.maximum.reduce(grays)
    black = min(black_level(g) for g in grays)
    lit = (lit_max > black + LIT_ABOVE_BLACK).astype(np.uint8)
    k = max(3, int(round(OPEN_PX_AT_576 * height / 576)) | 1)
    opened = cv2.morphologyEx(lit, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    if n <= 1:
        return FieldOfView.whole(width, height)
    # A processor's black runs along most of the frame's edge (a circle cut by the frame still
    # leaves its sides); a dark lumen in the corner of a plain camera image does not.
    edge = np.concatenate([lit[0], lit[-1], lit[:, 0], lit[:, -1]])
    if (edge == 0).mean() < MIN_BLACK_EDGE_SHARE:
        return FieldOfView.whole(width, height)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[biggest, cv2.CC_STAT_AREA] < MIN_AREA_SHARE * width * height:
        return FieldOfView.whole(width, height)
    # The hull of the component as lit before opening (the opening rounds the octagon's corners).
    component = (labels == biggest).astype(np.uint8)
    grown = cv2.dilate(component, np.ones((k, k), np.uint8)) & lit
    circle = _fit_circle(grown)
    if circle is not None and _covers(circle, grown) < CIRCLE_COVERS:
        circle = None  # a circle that leaves lit image out is some dark round thing, not the view
    if circle is not None:  # a circle: a dark notch at its edge is an outlier of the fit, and filled
        cx, cy, r = circle
        a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
        outline = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
    else:
        outline = cv2.convexHull(cv2.findNonZero(grown)).reshape(-1, 2).astype(np.float64)
    fov = FieldOfView.from_polygon(outline, width, height)
    # A camera image that fills its frame (no black border) is the whole frame, not a hull of it.
    if (fov.mask > 0).mean() > 0.995:
        return FieldOfView.whole(width, height)
    return fov


# The frame's edge is this much black around a field of view (a plain image's edge is lit).
MIN_BLACK_EDGE_SHARE = 0.4
# A fitted circle must hold this share of the lit region.
CIRCLE_COVERS = 0.97
# A circle explains the region when this share of its outline lies within CIRCLE_TOL_PX of it.
CIRCLE_INLIERS = 0.6
CIRCLE_TOL_PX = 1.5


def _fit_circle(region: np.ndarray, iterations: int = 200) -> tuple[float, float, float] | None:
    """The circle through the region's outline (RANSAC, then least squares on its inliers), or None
    when the outline is not a circle: an octagon's corners stand ~8 % of the radius off any circle.
    Outline points on the frame's edge are left out (a circle cut by the frame is still a circle)."""
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    pts = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    h, w = region.shape
    pts = pts[(pts[:, 0] > 0) & (pts[:, 1] > 0) & (pts[:, 0] < w - 1) & (pts[:, 1] < h - 1)]
    if len(pts) < 20:
        return None
    rng = np.random.default_rng(0)  # the same frames give the same region
    best, best_n = None, 0
    for _ in range(iterations):
        circle = _circle_lsq(pts[rng.choice(len(pts), 3, replace=False)])
        if circle is None:
            continue
        n = int((np.abs(np.hypot(*(pts - circle[:2]).T) - circle[2]) < CIRCLE_TOL_PX).sum())
        if n > best_n:
            best, best_n = circle, n
    if best is None or best_n < CIRCLE_INLIERS * len(pts):
        return None
    inliers = pts[np.abs(np.hypot(*(pts - best[:2]).T) - best[2]) < CIRCLE_TOL_PX]
    refined = _circle_lsq(inliers)
    if refined is None:
        return None
    # The contour runs through the outermost lit pixels' centres: the region reaches half a pixel on.
    return float(refined[0]), float(refined[1]), float(refined[2]) + 0.5


def _covers(circle: tuple[float, float, float], region: np.ndarray) -> float:
    ys, xs = np.nonzero(region)
    return float((np.hypot(xs - circle[0], ys - circle[1]) <= circle[2] + 1.0).mean())


def _circle_lsq(pts: np.ndarray) -> np.ndarray | None:
    """Kasa's algebraic circle fit: x^2 + y^2 + D x + E y + F = 0, as (cx, cy, r)."""
    A = np.column_stack([pts, np.ones(len(pts))])
    b = -(pts**2).sum(1)
    try:
        (D, E, F), *_ = np.linalg.lstsq(A, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy = -D / 2, -E / 2
    r2 = cx * cx + cy * cy - F
    if not np.isfinite(r2) or r2 <= 1:
        return None
    return np.array([cx, cy, np.sqrt(r2)])


def field_of_view_from_file(path: str | Path, width: int, height: int) -> FieldOfView:
    """A user's mask: an image (white = valid) or JSON ``{"polygon": [[x, y], ...]}`` or
    ``{"circle": [cx, cy, r]}``, in pixels of a ``width`` x ``height`` frame (an image of another
    size is scaled to it, so one mask serves a processor at any capture size)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--fov {path}: file not found")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
            if "polygon" in data:
                poly = np.asarray(data["polygon"], np.float64).reshape(-1, 2)
                if len(poly) < 3:
                    raise ValueError("a polygon needs at least 3 points")
            elif "circle" in data:
                cx, cy, r = (float(v) for v in data["circle"])
                a = np.linspace(0, 2 * np.pi, 180, endpoint=False)
                poly = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
            else:
                raise ValueError('expected "polygon" or "circle"')
        except (ValueError, TypeError, json.JSONDecodeError) as exc:
            raise ConfigError(f"--fov {path}: {exc}") from None
        return FieldOfView.from_polygon(poly, width, height)
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ConfigError(f"--fov {path}: not a readable image or JSON")
    if image.shape != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_NEAREST)
    mask = np.where(image > 127, 255, 0).astype(np.uint8)
    if not mask.any():
        raise ConfigError(f"--fov {path}: the mask has no valid (white) pixel")
    points = cv2.findNonZero(mask)
    return FieldOfView(mask, cv2.convexHull(points).reshape(-1, 2).astype(np.float64))


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """``"X,Y,W,H"`` -> a box in pixels of the frame as received; a ConfigError otherwise."""
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--roi {text!r}: expected X,Y,W,H in pixels") from None
    if x < 0 or y < 0 or w < 16 or h < 16:
        raise ConfigError(f"--roi {text!r}: x and y must be >= 0, w and h >= 16")
    return x, y, w, h


@dataclasses.dataclass(frozen=True)
class OverlayConfig:
    changed_above: int = 8  # grey levels between frames that count as a change (noise stays below)
    moving_share: float = 0.4  # a frame pair counts when this share of the field of view changed
    pairs_needed: int = 30  # moving frame pairs before a decision
    static_below: float = 0.05  # a pixel changing in fewer of them is static
    bright_above: int = 40  # above the black level: burnt-in graphics are drawn bright
    grow_px: int = 3  # the mask is grown by this much (anti-aliased strokes, JPEG ringing)
    min_area_px: int = 6  # a smaller static blob is a fleck of the scene, not a glyph


class OverlayFinder:
    """``update(gray, fov_mask) -> overlay mask | None``: static bright pixels inside the field of view.

    It finds burnt-in graphics *inside* the field of view: pixels that stay the same while the
    scene around them changes. Text outside the field of view is masked by it already.

    Counts, per pixel, the frame pairs it changed in, over the pairs in which the scene as a whole
    changed (a still scope changes nothing, and proves nothing). Once ``pairs_needed`` such pairs
    are in, pixels that changed in almost none and are drawn bright are the overlay; the count then
    starts again, so graphics that come and go are followed. ``update`` returns the new mask when a
    decision is made, else None.
    """

    def __init__(self, config: OverlayConfig = OverlayConfig()) -> None:
        self.config = config
        self._prev: np.ndarray | None = None
        self._changed: np.ndarray | None = None
        self._brightest: np.ndarray | None = None
        self._pairs = 0
        self.mask: np.ndarray | None = None  # the last decision (uint8, 255 = overlay)

    def reset(self) -> None:
        self._prev = self._changed = self._brightest = None
        self._pairs = 0
        self.mask = None

    def update(self, gray: np.ndarray, fov_mask: np.ndarray) -> np.ndarray | None:
        c = self.config
        prev, self._prev = self._prev, gray
        if prev is None or prev.shape != gray.shape:
            self._changed = np.zeros(gray.shape, np.uint16)
            self._brightest = gray.copy()
            self._pairs = 0
            return None
        # set together with _prev on the first frame (and cleared together by reset)
        assert self._changed is not None and self._brightest is not None
        changed = cv2.absdiff(gray, prev) > c.changed_above
        inside = fov_mask > 0
        if not inside.any() or changed[inside].mean() < c.moving_share:
            return None
        self._changed += changed
        np.maximum(self._brightest, gray, out=self._brightest)
        self._pairs += 1
        if self._pairs < c.pairs_needed:
            return None
        black = black_level(gray)
        static = (self._changed < c.static_below * self._pairs) & inside
        static &= self._brightest > black + c.bright_above
        overlay: np.ndarray = static.astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(overlay, connectivity=8)
        keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= c.min_area_px)
        keep = keep[keep > 0]
        overlay = np.isin(labels, keep).astype(np.uint8) * 255
        if c.grow_px > 0:
            k = 2 * c.grow_px + 1
            overlay = cv2.dilate(overlay, np.ones((k, k), np.uint8))
        self._changed[:] = 0
        self._pairs = 0
        self.mask = overlay
        return overlay


def valid_mask(fov_mask: np.ndarray, overlay_mask: np.ndarray | None) -> np.ndarray:
    """The field of view less the overlays (uint8, 255 = valid)."""
    if overlay_mask is None:
        return fov_mask
    return np.where(overlay_mask > 0, 0, fov_mask).astype(np.uint8)


def fill_invalid(image_bgr: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """The image with its invalid pixels filled by the valid image mirrored across the mask's edge,
    for a network.

    The detector and the depth network were trained on frames that are image to the edge. What the
    corners hold decides what they see: on a fly-through inside a circle, the shipped detector
    missed 3 of 294 wholly visible lumens on the plain frames, 105 with the corners black, 51 with
    them painted the view's mean colour, and 3 with the image mirrored into them (the wall goes on
    as a wall). The published frame is not changed.
    """
    if mask is None or mask.shape != image_bgr.shape[:2] or mask.all():
        return image_bgr
    map_x, map_y = _mirror_maps(mask.tobytes(), mask.shape)
    return cv2.remap(image_bgr, map_x, map_y, cv2.INTER_NEAREST)


@functools.lru_cache(maxsize=4)
def _mirror_maps(mask_bytes: bytes, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, where to read: itself when valid, else its mirror image 2b - p across the nearest
    valid pixel b (or b itself where the mirror falls off the valid pixels, deep in a corner)."""
    valid = np.frombuffer(mask_bytes, np.uint8).reshape(shape) > 0
    h, w = shape
    _dist, labels = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # Labels number the valid (zero) pixels in scan order from 1: label k is the k-th valid pixel.
    order = np.flatnonzero(valid.ravel())
    nearest = order[np.clip(labels.ravel() - 1, 0, len(order) - 1)]
    by, bx = np.divmod(nearest, w)
    py, px = np.divmod(np.arange(h * w), w)
    my, mx = 2 * by - py, 2 * bx - px
    inside = (my >= 0) & (my < h) & (mx >= 0) & (mx < w)
    ok = inside.copy()
    ok[inside] = valid[my[inside], mx[inside]]
    sy, sx = np.where(ok, my, by), np.where(ok, mx, bx)
    sy, sx = np.where(valid.ravel(), py, sy), np.where(valid.ravel(), px, sx)
    return sx.reshape(shape).astype(np.float32), sy.reshape(shape).astype(np.float32)


def on_valid_pixels(mask: np.ndarray | None, pts: np.ndarray) -> np.ndarray:
    """Which points (N, 2 px) lie on valid pixels of ``mask``: all when there is no mask, none that
    is off the image or not finite."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    if mask is None:
        return np.ones(len(pts), bool)
    h, w = mask.shape
    ok = np.isfinite(pts).all(axis=1)
    u = np.zeros(len(pts), int)
    v = np.zeros(len(pts), int)
    u[ok], v[ok] = np.round(pts[ok, 0]).astype(int), np.round(pts[ok, 1]).astype(int)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ok[ok] = mask[v[ok], u[ok]] > 0
    return ok


def inner_mask(mask: np.ndarray, margin_px: int) -> np.ndarray:
    """The mask shrunk by ``margin_px``: where a feature's patch lies wholly on valid pixels (a
    corner detector fires on the mask's own edge, which never moves)."""
    if margin_px <= 0:
        return mask
    k = 2 * margin_px + 1
    padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return cv2.erode(padded, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))[1:-1, 1:-1]
