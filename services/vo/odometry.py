"""Monocular keyframe VO: essential matrix to start a map, PnP against it to track, triangulation to grow it.

The world frame is the paper's: the first camera's body frame, x forward
(``T_world_cam0 = [R_BODY_CAM | 0]``).
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np

from services.vo.features import BACKENDS, Matches, make_matcher, sample_depth
from shared.geometry import R_BODY_CAM, invert
from shared.messages import TrackingState

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class VoConfig:
    backend: str = "flow"
    init_parallax_px: float = 5.0
    keyframe_parallax_px: float = 12.0
    keyframe_min_inliers: int = 60  # or a new keyframe once the map is down to this many inliers
    min_matches: int = 30
    min_pnp_inliers: int = 15
    essential_ransac_px: float = 1.0
    pnp_ransac_px: float = 2.0
    min_triangulation_deg: float = 0.5
    max_reprojection_px: float = 2.0
    # 1: each keyframe takes the depth network's scale; 0: triangulation alone, after the first map.
    # 0.3 lets the scale run away down long, far airways (seen: 2x the depth network's within 3 s),
    # and 1 stops that: on Table I (seeds 200-207) the flow VO scores 23.5 mm against 28.9 and the
    # drift preset 18.4 against 23.4, and on tuning seeds 100-103 the VO alone 36.2 against 46.7 mm.
    # It is not the default because the map-aided mode got worse with it (bench navigation, 9
    # procedures: 3.5 mm against 2.7; procedure 313 took a wrong branch in 2 of 3 filter seeds).
    # Without a map, pass --depth-scale-gain 1.
    depth_scale_gain: float = 0.3
    # The VO finds and tracks its features on the image's local contrast (features.local_contrast,
    # this sigma in px; 0: the grey image as it is), as the looming cue has since it was measured
    # there: the scope's LED shades the wall in a pattern that moves with the scope, not the wall,
    # and on a smooth wall its gradients are the corners KLT holds on to. Flow VO alone on tuning
    # seeds 100-103 (120 s, network depth), ATE / RPE on the grey image -> on the contrast:
    # 53.5 / 9.8 -> 21.7 / 5.1, 53.6 / 7.9 -> 56.1 / 4.4, 41.8 / 5.9 -> 17.7 / 4.1,
    # 37.9 / 11.6 -> 12.5 / 2.4 (mm / deg), and 100 losses -> 31.
    contrast_sigma_px: float = 8.0
    # A tracked step faster than this is no scope's (insertion runs at a few mm/s, a quick pull back
    # at a few tens): the VO core declares the frame lost and starts a new map (VoCore._faster_than_a_scope).
    max_speed_mm_s: float = 50.0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"VO backend {self.backend!r}: one of {', '.join(BACKENDS)}")


@dataclasses.dataclass(frozen=True)
class VoEstimate:
    T_world_cam: np.ndarray
    state: TrackingState
    n_inliers: int
    n_matches: int
    keyframe: bool


def _pose_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """T_cam_world from x_cam = R x_world + t."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


class MonocularVO:
    """``update(gray, depth_mm=None) -> VoEstimate``, one call per frame.

    One map lives from an initialisation to a loss. Initialisation waits until the
    features of the first keyframe have moved far enough (``init_parallax_px``),
    then takes the relative pose from an essential matrix (RANSAC) and
    ``recoverPose`` and triangulates the inliers. Every later frame is located by
    PnP (RANSAC) against those 3D points, so its translation has the map's scale
    and no per-frame scale has to be guessed. When the features have moved
    ``keyframe_parallax_px`` from the keyframe, or PnP is down to
    ``keyframe_min_inliers`` with at least ``init_parallax_px`` of parallax to
    triangulate from, the frame becomes the next keyframe: the points that are still
    inliers are carried over and new ones are triangulated between the two
    keyframe poses, in the same scale.

    Scale: a monocular map has none of its own. With a depth map of the frame
    (the depth service's estimate, never the truth; in the service, the newest one
    at most a few frames old, so insertion biases it by a percent or so) the first map is scaled so the
    triangulated depths match it, which puts the trajectory in millimetres; without
    one the first baseline is the unit. At each keyframe the map is pulled towards the
    depth map's scale again (``depth_scale_gain`` of the way, in log scale:
    triangulation alone lets the scale random-walk, and it runs away where the
    airway is long and the features far). After a loss, a new map starts at the last
    good pose, scaled by depth again or, failing that, by the last map's mean
    keyframe baseline, so the trajectory stays continuous.
    """

    def __init__(
        self, K: np.ndarray, config: VoConfig | None = None, T_world_start: np.ndarray | None = None
    ) -> None:
        """``T_world_start``: where the first map starts (default the paper's frame, at the origin);
        a restarted VO service passes the fused pose, so its world frame is the one it left."""
        self.K = np.asarray(K, dtype=np.float64)
        self.config = config or VoConfig()
        self.matcher = make_matcher(self.config.backend)
        if T_world_start is None:
            self.T_world_cam = np.eye(4)
            self.T_world_cam[:3, :3] = R_BODY_CAM
        else:
            self.T_world_cam = np.array(T_world_start, dtype=np.float64)
        self.T_world_start = self.T_world_cam.copy()
        self._T_world_kf = self.T_world_cam.copy()
        self._points_world: np.ndarray | None = None  # (N_ref, 3), NaN where a feature has no 3D point
        self._baselines: list[float] = []  # keyframe baselines of the current map, map units
        self._unit_scale = 1.0  # baseline length for a map started without depth
        self.n_maps = 0
        self.n_losses = 0

    @property
    def tracking(self) -> bool:
        return self._points_world is not None

    def update(self, gray: np.ndarray, depth_mm: np.ndarray | None = None) -> VoEstimate:
        matches = self.matcher.match(gray)
        if not self.tracking:
            return self._initialise(matches, depth_mm)
        return self._track(matches, depth_mm)

    # -- a map from two views ------------------------------------------------------------------------
    def _initialise(self, m: Matches, depth_mm: np.ndarray | None) -> VoEstimate:
        c = self.config
        waiting = VoEstimate(self.T_world_cam.copy(), TrackingState.INITIALIZING, 0, len(m), False)
        if len(m) < c.min_matches:
            self.matcher.reset()  # the keyframe's features are gone: the next frame is the new one
            return waiting
        if m.parallax_px() < c.init_parallax_px:
            return waiting
        E, mask = cv2.findEssentialMat(m.ref_pts, m.cur_pts, self.K, cv2.RANSAC, 0.999, c.essential_ransac_px)
        if E is None or E.shape != (3, 3):
            return waiting
        _, R, t, mask, X_h = cv2.recoverPose(E, m.ref_pts, m.cur_pts, self.K, distanceThresh=1e4, mask=mask)
        inliers = mask.ravel() > 0
        X_ref = (X_h[:3] / X_h[3]).T  # in the keyframe's camera, |t| = 1
        X_cur = X_ref @ R.T + t.ravel()
        good = inliers & (X_ref[:, 2] > 0) & (X_cur[:, 2] > 0) & np.isfinite(X_ref).all(axis=1)
        good &= self._wide_enough(X_ref, -R.T @ t.ravel())
        if good.sum() < c.min_pnp_inliers:
            return waiting
        scale = self._unit_scale
        if depth_mm is not None:
            measured = sample_depth(depth_mm, m.cur_pts[good])
            ok = np.isfinite(measured) & (measured > 0)
            if ok.sum() >= c.min_pnp_inliers:
                scale = float(np.median(measured[ok] / X_cur[good][ok, 2]))
        T_cur_kf = _pose_from_rt(R, t * scale)
        self.T_world_cam = self._T_world_kf @ invert(T_cur_kf)
        points_kf = X_ref * scale
        world = points_kf @ self._T_world_kf[:3, :3].T + self._T_world_kf[:3, 3]
        mapped = np.full((len(m), 3), np.nan)
        mapped[good] = world[good]
        self._baselines = [scale]
        self.n_maps += 1
        log.debug("VO map %d started with %d points, scale %.3g", self.n_maps, int(good.sum()), scale)
        self._new_keyframe(mapped)
        return VoEstimate(self.T_world_cam.copy(), TrackingState.TRACKING, int(good.sum()), len(m), True)

    def _wide_enough(self, X_ref: np.ndarray, centre_cur_in_ref: np.ndarray) -> np.ndarray:
        """Points whose two viewing rays meet at least ``min_triangulation_deg`` apart."""
        a = X_ref / np.linalg.norm(X_ref, axis=1, keepdims=True)
        b = X_ref - centre_cur_in_ref
        b = b / np.linalg.norm(b, axis=1, keepdims=True)
        cos = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
        return np.degrees(np.arccos(cos)) >= self.config.min_triangulation_deg

    # -- tracking against the map --------------------------------------------------------------------
    def _track(self, m: Matches, depth_mm: np.ndarray | None) -> VoEstimate:
        c = self.config
        assert self._points_world is not None  # update tracks only while there is a map
        points = self._points_world[m.ref_idx] if len(m) else np.zeros((0, 3))
        has_3d = np.isfinite(points).all(axis=1)
        if has_3d.sum() < c.min_pnp_inliers:
            return self._lose(len(m), "too few mapped features tracked")
        T_cam_world = invert(self.T_world_cam)
        rvec0, _ = cv2.Rodrigues(T_cam_world[:3, :3])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points[has_3d],
            m.cur_pts[has_3d].astype(np.float64),
            self.K,
            None,
            rvec0.copy(),
            T_cam_world[:3, 3].copy().reshape(3, 1),
            useExtrinsicGuess=True,
            iterationsCount=100,
            reprojectionError=c.pnp_ransac_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        n_inliers = 0 if inl is None else len(inl)
        if not ok or n_inliers < c.min_pnp_inliers:
            return self._lose(len(m), f"PnP found {n_inliers} inliers")
        R, _ = cv2.Rodrigues(rvec)
        self.T_world_cam = invert(_pose_from_rt(R, tvec))
        # At the next keyframe, outliers of this pose lose their 3D point: mismatches, or points on
        # moving tissue. (Until then PnP's RANSAC keeps rejecting them.)
        inlier_mask = np.zeros(len(m), bool)
        inlier_mask[np.flatnonzero(has_3d)[inl.ravel()]] = True
        # A keyframe needs parallax to triangulate from: below init_parallax_px the new points
        # would be noise and, keyframe after keyframe, the map's scale would shrink away.
        parallax = m.parallax_px()
        keyframe = parallax >= c.keyframe_parallax_px or (
            n_inliers < c.keyframe_min_inliers and parallax >= c.init_parallax_px
        )
        if keyframe:
            carried = np.where(inlier_mask[:, None], points, np.nan)
            mapped = self._triangulate(m, carried)
            if depth_mm is not None and c.depth_scale_gain > 0:
                mapped = self._rescale_to_depth(mapped, m.cur_pts, depth_mm)
            self._new_keyframe(mapped)
        return VoEstimate(self.T_world_cam.copy(), TrackingState.TRACKING, n_inliers, len(m), keyframe)

    def _triangulate(self, m: Matches, carried: np.ndarray) -> np.ndarray:
        """``carried`` with the matches that have no 3D point yet triangulated between keyframe and now."""
        new = ~np.isfinite(carried).all(axis=1)
        if not new.any():
            return carried
        T_kf_world, T_cur_world = invert(self._T_world_kf), invert(self.T_world_cam)
        P_kf, P_cur = self.K @ T_kf_world[:3], self.K @ T_cur_world[:3]
        ref, cur = m.ref_pts[new].T.astype(np.float64), m.cur_pts[new].T.astype(np.float64)
        X_h = cv2.triangulatePoints(P_kf, P_cur, ref, cur)
        X = (X_h[:3] / X_h[3]).T
        x_kf = X @ T_kf_world[:3, :3].T + T_kf_world[:3, 3]
        x_cur = X @ T_cur_world[:3, :3].T + T_cur_world[:3, 3]
        good = np.isfinite(X).all(axis=1) & (x_kf[:, 2] > 0) & (x_cur[:, 2] > 0)
        proj = x_cur @ self.K.T
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - m.cur_pts[new], axis=1)
        good &= err < self.config.max_reprojection_px
        centre_cur_in_kf = (T_kf_world @ self.T_world_cam)[:3, 3]
        good &= self._wide_enough(x_kf, centre_cur_in_kf)
        out = carried.copy()
        rows = np.flatnonzero(new)
        out[rows[good]] = X[good]
        self._baselines.append(float(np.linalg.norm(centre_cur_in_kf)))
        return out

    def _rescale_to_depth(self, mapped: np.ndarray, cur_pts: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
        """Pull the map's scale towards the depth map's, about the current camera centre.

        Triangulation keeps the scale consistent from keyframe to keyframe but
        lets it random-walk; the depth network's estimate is noisy per pixel but
        has no drift, so their median ratio, raised to ``depth_scale_gain``, is
        applied at each keyframe.
        """
        has_3d = np.isfinite(mapped).all(axis=1)
        if has_3d.sum() < self.config.min_pnp_inliers:
            return mapped
        T_cur_world = invert(self.T_world_cam)
        z_map = mapped[has_3d] @ T_cur_world[2, :3] + T_cur_world[2, 3]
        z_net = sample_depth(depth_mm, cur_pts[has_3d])
        ok = (z_map > 0) & np.isfinite(z_net) & (z_net > 0)
        if ok.sum() < self.config.min_pnp_inliers:
            return mapped
        ratio = float(np.median(z_net[ok] / z_map[ok])) ** self.config.depth_scale_gain
        centre = self.T_world_cam[:3, 3]
        out = mapped.copy()
        out[has_3d] = centre + ratio * (mapped[has_3d] - centre)
        return out

    def _new_keyframe(self, mapped: np.ndarray) -> None:
        """The current frame becomes the keyframe; ``mapped`` holds the 3D points of its matched features."""
        self.matcher.promote()
        n_ref = self.matcher.n_reference()
        points = np.full((n_ref, 3), np.nan)
        points[: len(mapped)] = mapped
        self._points_world = points
        self._T_world_kf = self.T_world_cam.copy()

    def restart_at(self, T_world_cam: np.ndarray) -> None:
        """Drop the map and start a new one from this pose (after an estimate that could not be used)."""
        self.T_world_cam = np.array(T_world_cam, dtype=np.float64)
        self._points_world = None
        self._T_world_kf = self.T_world_cam.copy()
        self.matcher.reset()

    def _lose(self, n_matches: int, why: str) -> VoEstimate:
        """Declare tracking lost; the next frames start a new map from the last good pose."""
        self.n_losses += 1
        log.debug("VO lost (%s); reinitialising from the last good pose", why)
        if self._baselines:
            self._unit_scale = float(np.mean(self._baselines))
        self._points_world = None
        self._T_world_kf = self.T_world_cam.copy()
        self.matcher.reset()
        return VoEstimate(self.T_world_cam.copy(), TrackingState.LOST, 0, n_matches, False)
