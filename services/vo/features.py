"""Feature backends of the VO: find a keyframe's features again in a later frame.

:func:`make_matcher` gives one by name (``orb``, ``sift`` or ``flow``). A learned matcher (LoFTR, as
the paper's VO uses) is not offered: its weights cannot be downloaded here, and a matcher without
trained weights would be a fake.
"""

from __future__ import annotations

import dataclasses
from typing import TypedDict

import cv2
import numpy as np

from shared.fov import on_valid_pixels

BACKENDS = ("orb", "sift", "flow")


@dataclasses.dataclass(frozen=True)
class Matches:
    ref_idx: np.ndarray  # (M,) indices into the reference's features
    ref_pts: np.ndarray  # (M, 2) float32 px, in the reference frame
    cur_pts: np.ndarray  # (M, 2) float32 px, in the matched frame

    def __len__(self) -> int:
        return len(self.ref_idx)

    def parallax_px(self) -> float:
        """Median image displacement of the matches."""
        if not len(self):
            return 0.0
        return float(np.median(np.linalg.norm(self.cur_pts - self.ref_pts, axis=1)))


class _KltParams(TypedDict):
    winSize: tuple[int, int]
    maxLevel: int
    criteria: tuple[int, int, float]


# Pyramidal KLT as both the flow backend and the looming cue use it (through track_klt).
KLT_PARAMS: _KltParams = dict(
    winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
)


# Features keep this far inside the frame's valid pixels: a corner detector fires on the field of
# view's own edge (static, so it drags the VO towards no motion), and a KLT window or ORB patch
# that reaches the black measures the mask, not the scene. The KLT window is 21 px, ORB's 15 px.
FEATURE_MARGIN_PX = 10


def track_klt(
    prev: np.ndarray, gray: np.ndarray, pts: np.ndarray, fb_max_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """KLT from ``prev`` to ``gray`` with a forward-backward check: (new (N, 2) float32, ok (N,) bool)."""
    p0 = np.asarray(pts, np.float32).reshape(-1, 1, 2)
    # cv2's stubs want an array for nextPts; None (OpenCV allocates the output) is what its docs use.
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, **KLT_PARAMS)  # type: ignore[call-overload]
    back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, None, **KLT_PARAMS)  # type: ignore[call-overload]
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_max_px)
    return p1.reshape(-1, 2), ok


def local_contrast(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    """The image less its local mean, over its local spread (Gaussians of ``sigma_px``), as uint8
    around 128: what stays is the surface's own texture, not the light's smooth shading."""
    g = gray.astype(np.float32)
    detail = g - cv2.GaussianBlur(g, (0, 0), sigma_px)
    spread = np.sqrt(cv2.GaussianBlur(detail * detail, (0, 0), sigma_px)) + CONTRAST_FLOOR
    return np.clip(128.0 + CONTRAST_GAIN * detail / spread, 0, 255).astype(np.uint8)


# The spread's floor (grey levels), so that flat noise is not blown up to full contrast, and the
# gain that maps one local spread to grey levels.
CONTRAST_FLOOR = 2.0
CONTRAST_GAIN = 40.0


def sample_depth(depth_mm: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """The depth map at each (u, v) point, nearest pixel, clamped to the image."""
    h, w = depth_mm.shape
    u = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    return depth_mm[v, u].astype(np.float64)


_EMPTY = Matches(np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32))


class DescriptorMatcher:
    """ORB or SIFT keypoints, matched by descriptor with the ratio test.

    Each reference feature is matched by its most recent appearance (the
    descriptor and position it had when last matched), not its keyframe one,
    so a feature is followed while the view changes gradually, as ORB-SLAM2
    tracks its map from frame to frame; a match may move at most
    ``max_step_px`` from where the feature was last seen.
    """

    def __init__(self, kind: str, n_features: int = 1500, ratio: float = 0.8, max_step_px: float = 40.0):
        if kind == "orb":
            self.detector: cv2.Feature2D = cv2.ORB.create(
                nfeatures=n_features, fastThreshold=5, edgeThreshold=15, patchSize=15
            )
            self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        elif kind == "sift":
            self.detector = cv2.SIFT.create(nfeatures=n_features, contrastThreshold=0.01)
            self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        else:
            raise ValueError(f"descriptor backend {kind!r}: orb or sift")
        self.ratio = ratio
        self.max_step_px = max_step_px
        self._ref_pts: np.ndarray | None = None  # where each reference feature was in the keyframe
        self._seen_pts: np.ndarray | None = None  # and where it was last matched
        self._seen_desc: np.ndarray | None = None  # with the descriptor it had then
        self._last: tuple[np.ndarray, np.ndarray | None, np.ndarray] | None = None  # pts, desc, cur_idx
        self.mask: np.ndarray | None = None  # where features may be found (uint8, 255); None: anywhere
        # A match is to the keyframe's features as last seen, maybe frames ago: no frame-to-frame
        # tracks for the looming cue to reuse (see FlowMatcher.last_step).
        self.last_step: tuple[np.ndarray, np.ndarray] | None = None

    def _detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        mask = self.mask if self.mask is not None and self.mask.shape == gray.shape else None
        keypoints, descriptors = self.detector.detectAndCompute(gray, mask)
        pts = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        return pts, descriptors

    def match(self, gray: np.ndarray) -> Matches:
        pts, desc = self._detect(gray)
        if self._ref_pts is None:
            self._last = (pts, desc, np.arange(len(pts)))
            self._adopt(pts, desc)
            return Matches(np.arange(len(pts)), pts, pts.copy())
        ref_desc, seen_pts = self._seen_desc, self._seen_pts
        assert seen_pts is not None  # _adopt sets it with _ref_pts
        if desc is None or ref_desc is None or len(desc) < 2 or len(ref_desc) < 2:
            self._last = (pts, desc, np.zeros(0, np.int64))
            return _EMPTY
        cur_list: list[int] = []
        ref_list: list[int] = []
        taken = set()
        for pair in self.matcher.knnMatch(desc, ref_desc, k=2):
            if len(pair) < 2 or pair[0].distance >= self.ratio * pair[1].distance:
                continue
            q, r = pair[0].queryIdx, pair[0].trainIdx
            if r in taken or np.hypot(*(pts[q] - seen_pts[r])) > self.max_step_px:
                continue
            taken.add(r)
            cur_list.append(q)
            ref_list.append(r)
        cur_idx, ref_idx = np.array(cur_list, np.int64), np.array(ref_list, np.int64)
        seen_pts[ref_idx] = pts[cur_idx]
        ref_desc[ref_idx] = desc[cur_idx]
        self._last = (pts, desc, cur_idx)
        return Matches(ref_idx, self._ref_pts[ref_idx], pts[cur_idx])

    def _adopt(self, pts: np.ndarray, desc: np.ndarray | None) -> None:
        self._ref_pts, self._seen_pts = pts, pts.copy()
        self._seen_desc = None if desc is None else desc.copy()

    def promote(self) -> None:
        assert self._last is not None  # promote follows a match
        pts, desc, cur_idx = self._last
        # Matched features first, in match order; then the rest of that frame's features.
        order = np.concatenate([cur_idx, np.setdiff1d(np.arange(len(pts)), cur_idx)]).astype(np.int64)
        self._adopt(pts[order], desc[order] if desc is not None else None)

    def n_reference(self) -> int:
        return 0 if self._ref_pts is None else len(self._ref_pts)

    def reset(self) -> None:
        self._ref_pts = self._seen_pts = self._seen_desc = self._last = None


class FlowMatcher:
    """Shi-Tomasi corners of the reference, tracked frame to frame with pyramidal KLT."""

    def __init__(self, n_features: int = 600, min_distance: int = 7, fb_max_px: float = 1.0) -> None:
        self.n_features = n_features
        self.min_distance = min_distance
        self.fb_max_px = fb_max_px
        self._ref_pts: np.ndarray | None = None
        self._prev: np.ndarray | None = None  # previous gray frame
        self._alive_idx = np.zeros(0, np.int64)  # reference indices still tracked
        self._alive_pts = np.zeros((0, 2), np.float32)  # where they are in the previous frame
        self.mask: np.ndarray | None = None  # where features may be found (uint8, 255); None: anywhere
        # The last match's tracks from the previous frame to this one, (prev (N, 2), cur (N, 2)), or
        # None if it tracked nothing (a first frame, after a reset): the looming cue reuses them.
        self.last_step: tuple[np.ndarray, np.ndarray] | None = None

    def _usable_mask(self, gray: np.ndarray) -> np.ndarray | None:
        return self.mask if self.mask is not None and self.mask.shape == gray.shape else None

    def _corners(self, gray: np.ndarray, avoid: np.ndarray, n: int) -> np.ndarray:
        valid = self._usable_mask(gray)
        mask = np.full(gray.shape, 255, np.uint8) if valid is None else valid.copy()
        for x, y in avoid.astype(int):
            cv2.circle(mask, (int(x), int(y)), self.min_distance, 0, -1)
        found = cv2.goodFeaturesToTrack(gray, n, 0.01, self.min_distance, mask=mask, blockSize=7)
        return np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)

    def match(self, gray: np.ndarray) -> Matches:
        self.last_step = None
        if self._ref_pts is None:
            self._ref_pts = self._corners(gray, np.zeros((0, 2)), self.n_features)
            self._alive_idx = np.arange(len(self._ref_pts))
            self._alive_pts = self._ref_pts.copy()
            self._prev = gray
            return Matches(self._alive_idx, self._ref_pts, self._ref_pts.copy())
        if len(self._alive_pts):
            assert self._prev is not None  # set with _ref_pts
            p1, ok = track_klt(self._prev, gray, self._alive_pts, self.fb_max_px)
            h, w = gray.shape
            ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
            ok &= on_valid_pixels(self._usable_mask(gray), p1)  # a track that slid onto the mask is lost
            self.last_step = (self._alive_pts[ok].copy(), p1[ok].astype(np.float32))
            self._alive_idx, self._alive_pts = self._alive_idx[ok], p1[ok].astype(np.float32)
        self._prev = gray
        return Matches(self._alive_idx, self._ref_pts[self._alive_idx], self._alive_pts.copy())

    def promote(self) -> None:
        room = self.n_features - len(self._alive_pts)
        # goodFeaturesToTrack reads maxCorners <= 0 as "no limit": a full set gets no fresh corners.
        if room > 0:
            assert self._prev is not None  # promote follows a match
            fresh = self._corners(self._prev, self._alive_pts, room)
        else:
            fresh = np.zeros((0, 2), np.float32)
        self._ref_pts = np.concatenate([self._alive_pts, fresh]).astype(np.float32)
        self._alive_idx = np.arange(len(self._ref_pts))
        self._alive_pts = self._ref_pts.copy()

    def n_reference(self) -> int:
        return 0 if self._ref_pts is None else len(self._ref_pts)

    def reset(self) -> None:
        self._ref_pts = self._prev = None
        self._alive_idx = np.zeros(0, np.int64)
        self._alive_pts = np.zeros((0, 2), np.float32)


def make_matcher(backend: str) -> DescriptorMatcher | FlowMatcher:
    """The feature backend of that name.

    Every backend has the same two calls. ``match(gray)`` finds the current
    reference (keyframe) features in ``gray`` and returns which reference feature
    went where; ``promote()`` makes the frame of the last ``match`` the new
    reference, with the matched features first and in match order, so a caller can
    carry per-feature state (3D points) across keyframes by position.

    - ``orb``: ORB (FAST + rBRIEF), Hamming brute force with Lowe's ratio test, as
      ORB-SLAM2 matches;
    - ``sift``: SIFT with L2 brute force and the ratio test;
    - ``flow``: Shi-Tomasi corners tracked frame to frame by pyramidal KLT, with a
      forward-backward check; each promotion tops the set up with new corners.
    """
    if backend == "flow":
        return FlowMatcher()
    if backend in ("orb", "sift"):
        return DescriptorMatcher(backend)
    raise ValueError(f"VO backend {backend!r}: one of {', '.join(BACKENDS)}")
