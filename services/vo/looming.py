"""Looming: the insertion-speed cue from the radial expansion of features (the paper's orientation section).

:class:`LoomingEstimator` gives a :class:`LoomingCue` per frame pair; ``bronchovo bench vo`` measures
how well each of its cues tracks the true insertion speed (see docs/decisions.md, "Looming speed: a
robust fit of the camera's translation").
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import least_squares

from services.vo.features import local_contrast, sample_depth, track_klt
from shared.fov import on_valid_pixels


@dataclasses.dataclass(frozen=True)
class LoomingCue:
    """The speed cues between two frames.

    A feature at radial distance ``rho`` from the principal point, on a camera
    that translates along its optical axis at ``v_z``, moves outward at
    ``rho_dot = rho * v_z / Z`` (Z its depth). The paper writes ``rho_dot ~ v_z / Z``
    and takes the median ``rho_dot`` over tracked features as its scaled speed
    cue; that is ``rho_dot_median`` (px/s, > 0 on insertion). The
    factor ``rho`` it drops depends on where the features happen to lie, so two
    better-normalised cues are kept beside it:

    - ``rho_rate_median``: median of ``rho_dot / rho`` = ``v_z / Z`` (1/s), free of
      the feature layout but still scaled by the unknown depth;
    - ``speed_mm_s``: ``v_z`` (mm/s), the depth-aware cue, with the depth Z0 of each
      feature read from the depth service's map of the earlier frame; None without one.
      By default (``speed_model="translation"``) it is the ``t_z`` of a robust fit of the
      camera's whole translation to every feature's derotated flow (see
      :meth:`LoomingEstimator._translation_speed`): close to a wall the sideways motion
      makes radial flow of its own, which a model of pure insertion reads as speed.
      ``speed_model="radial"`` is that model: the median of ``rho_dot * Z0 / rho1``, exact
      for pure insertion (``rho_dot * Z0 / rho0`` would read ``v_z * Z0 / Z1``).
    """

    rho_dot_median: float  # px/s
    rho_rate_median: float  # 1/s
    speed_mm_s: float | None
    n_features: int
    valid: bool


RotationSource = Literal["depth", "vo", "none"]
SpeedModel = Literal["radial", "translation"]


@dataclasses.dataclass(frozen=True)
class LoomingConfig:
    # How the camera's rotation between the two frames is found and removed: "depth" (PnP on
    # depth-back-projected features, falling back to the VO's rotation without a depth map), "vo"
    # (the VO's rotation only) or "none".
    rotation: RotationSource = "depth"
    n_features: int = 300
    min_features: int = 20
    min_radius_frac: float = 0.1  # features closer to the principal point than this (of the width) are
    # left out of the ratio cues, where rho -> 0 divides noise by nothing
    fb_max_px: float = 1.0
    # PnP inliers (1 px) for the rotation from depth; few pass with a network's depth, yet the
    # rotation they give is sharp (demanding min_features of them: r 0.52 instead of 0.69 on seed 0)
    min_rotation_inliers: int = 8
    # How the metric speed is read from the derotated flow and the depth: "radial", the median of
    # rho_dot Z0 / rho1 (pure insertion assumed), or "translation", a robust fit of the camera's
    # translation (tx, ty, tz) to every feature's flow, whose tz is the speed. With the simulator's
    # true depth on bench navigation's procedure 307 (close to the wall as it backs out of a leaf),
    # the radial median tracked the true speed at r 0.36 (mean error 1.31 mm/s, retractions 8.3);
    # the fit at r 0.93 (0.47 mm/s, retractions 1.4). With the depth network's depth the two were
    # alike (r 0.86 and 0.87): the network's depth, not the model, limits the cue there.
    speed_model: SpeedModel = "translation"
    translation_f_scale_px: float = 1.0  # the fit's robust loss: residuals beyond this (px) count less
    # No speed when the fit's residuals spread wider than this (px, 1.4826 x their median absolute
    # value): the flow is then no camera translation's (see _translation_speed). With the network's
    # depth on procedure 304's first 30 s, 2.5 px drops 7.5 % of its cues (mean error 3.4 mm/s,
    # against 1.1 for the rest); on 320 none; the spread's median is 0.3-0.8 px.
    max_fit_spread_px: float = 2.5
    # Features are found and tracked on the image's local contrast (features.local_contrast, this
    # sigma in px; 0: the raw image). The LED's falloff shades a smooth wall in a pattern that moves
    # with the scope, not with the wall, and on texture-poor walls its gradients are the corners KLT
    # would hold on to. Tuning seeds 10-12, network depth, r of the cue against the true speed:
    # phantom-like look at 4 fps 0.25 -> 0.91 (sigma 2: 0.79, 4: 0.88, 12: 0.91, 16: 0.87);
    # randomised looks at 10 fps 0.74 -> 0.82, at 4 fps 0.83 -> 0.91. Specular highlights, which
    # ride with the light too, were then masked out as well (no feature within 4 px of a pixel at
    # 250 or above): 0.908 on the phantom-like look, so they are not.
    contrast_sigma_px: float = 8.0


class LoomingEstimator:
    """``update(gray, t_s, depth_mm=None) -> LoomingCue | None``: the cue between this frame and the last.

    All three cues come out better when the camera's rotation between the frames is
    removed first: rotation adds flow with a radial part that has nothing to do
    with insertion, and the operator's tremor makes plenty. With a depth map the
    rotation comes from PnP on the back-projected features (see
    ``_rotation_from_depth``); without one, from the VO's poses if the caller
    passes them; otherwise the flow is used as it is.

    ``depth_mm`` is the depth map of the *previous* frame (where the features were found), if known.
    ``tracks``, features already tracked from the previous frame to this one on this same local
    contrast (the flow VO's, see ``FlowMatcher.last_step``), are used instead of finding and tracking
    features of its own, which cost as much as the VO's own tracking (about 12 ms of 35 a frame at
    256x256 here). With fewer than ``min_features`` of them, it tracks its own.
    """

    def __init__(self, K: np.ndarray, config: LoomingConfig | None = None) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.config = config or LoomingConfig()
        self._prev: tuple[np.ndarray, float] | None = None  # (the image features are found on, t_s)
        self.mask: np.ndarray | None = None  # where features may be found (uint8, 255); None: anywhere

    def update(
        self,
        gray: np.ndarray,
        t_s: float,
        depth_mm: np.ndarray | None = None,
        R_cur_prev: np.ndarray | None = None,
        tracks: tuple[np.ndarray, np.ndarray] | None = None,
        contrast: np.ndarray | None = None,
    ) -> LoomingCue | None:
        """``contrast``: this frame's ``local_contrast`` at the config's sigma, if the caller has it."""
        c = self.config
        image = contrast
        if image is None:
            image = local_contrast(gray, c.contrast_sigma_px) if c.contrast_sigma_px > 0 else gray
        prev, self._prev = self._prev, (image, t_s)
        if prev is None or t_s <= prev[1]:
            return None
        if tracks is None or len(tracks[0]) < c.min_features:
            tracks = self._track(prev[0], image)
        return self._cue(*tracks, t_s - prev[1], depth_mm, R_cur_prev)

    def _track(self, prev: np.ndarray, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Features of the previous image and where they are in this one: (p0 (N, 2), p1 (N, 2))."""
        c = self.config
        mask = self.mask if self.mask is not None and self.mask.shape == prev.shape else None
        found = cv2.goodFeaturesToTrack(prev, c.n_features, 0.01, 5, mask=mask, blockSize=7)
        if found is None:
            return np.zeros((0, 2)), np.zeros((0, 2))
        p0 = found.reshape(-1, 2).astype(np.float32)
        p1, ok = track_klt(prev, image, p0, c.fb_max_px)
        ok &= on_valid_pixels(mask, p1)  # only the scene's own pixels loom
        return p0[ok], p1[ok]

    def _cue(self, p0: np.ndarray, p1: np.ndarray, dt: float, depth_mm, R_cur_prev) -> LoomingCue:
        c = self.config
        p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        if len(p0) < c.min_features:
            return LoomingCue(0.0, 0.0, None, len(p0), False)
        z = sample_depth(depth_mm, p0) if depth_mm is not None else None
        has_z = None if z is None else np.isfinite(z) & (z > 0)
        R = R_cur_prev if c.rotation != "none" else None
        if c.rotation == "depth" and has_z is not None and has_z.sum() >= c.min_features:
            assert z is not None  # has_z is set only with z
            from_depth = self._rotation_from_depth(p0[has_z], z[has_z], p1[has_z])
            R = from_depth if from_depth is not None else R
        p0_derotated = p0 if R is None else self._derotate(p0, R)
        seen = np.isfinite(p0_derotated).all(axis=1)  # a rotation can send a point to infinity
        if not seen.any():
            return LoomingCue(0.0, 0.0, None, len(p0), False)
        centre = self.K[:2, 2]
        rho0 = np.linalg.norm(p0_derotated - centre, axis=1)
        rho1 = np.linalg.norm(p1 - centre, axis=1)
        rho_dot = (rho1 - rho0) / dt
        # rho0 > 0 too: with a principal point at or left of the image's edge the threshold is <= 0
        away = seen & (rho0 >= c.min_radius_frac * 2 * centre[0]) & (rho0 > 0)
        rate = rho_dot[away] / rho0[away]
        speed = None
        if c.speed_model == "translation" and has_z is not None and has_z.sum() >= c.min_features:
            assert z is not None
            speed = self._translation_speed(p0[has_z], z[has_z], p1[has_z], R, dt)
        elif c.speed_model == "radial" and has_z is not None and (has_z & away).sum() >= c.min_features:
            # Z0 along the optical axis, of the feature in the earlier frame. rho = f X / Z, so
            # (rho1 - rho0) / rho1 = 1 - Z1 / Z0 = v_z dt / Z0, and rho_dot Z0 / rho1 = v_z exactly;
            # dividing by rho0 instead reads v_z Z0 / Z1 (+3 % at 6 mm/s and 10 fps 20 mm away).
            assert z is not None
            both = away & has_z & (rho1 > 0)
            speed = float(np.median(rho_dot[both] / rho1[both] * z[both]))
        return LoomingCue(
            float(np.median(rho_dot[seen])),
            float(np.median(rate)) if rate.size else 0.0,
            speed,
            len(p0),
            True,
        )

    def _translation_speed(
        self, p0: np.ndarray, z0: np.ndarray, p1: np.ndarray, R_cur_prev: np.ndarray | None, dt: float
    ) -> float | None:
        """v_z (mm/s) from a robust fit of the camera's translation t to the features' flow.

        A point X of the earlier camera, turned by the rotation alone, is X' = R X at depth Z' in
        normalised coordinates (x0, y0); the camera then moves by t, so (x1 - x0) Z' = x1 t_z - t_x
        and (y1 - y0) Z' = y1 t_z - t_y: exact, and linear in t. Each equation is divided by Z' so
        that its residual is in image units (the robust loss's scale, in px, then means the same
        everywhere), and a wrong depth or a mistracked feature is a residual the loss discounts.
        """
        K_inv = np.linalg.inv(self.K)
        rays = np.c_[p0, np.ones(len(p0))] @ K_inv.T
        if R_cur_prev is not None:
            rays = rays @ np.asarray(R_cur_prev, dtype=np.float64).T
        ahead = rays[:, 2] > 1e-6
        if ahead.sum() < self.config.min_features:
            return None
        rays, z0, p1 = rays[ahead], z0[ahead], p1[ahead]
        z_rot = z0 * rays[:, 2]  # Z' = Z0 (R x0_h)_z: the depth after the rotation alone
        x0 = rays[:, :2] / rays[:, 2:3]
        x1 = (np.c_[p1, np.ones(len(p1))] @ K_inv.T)[:, :2]
        inv_z = 1.0 / z_rot

        # residuals = flow - J t, linear: J is constant, and given, so the solver need not difference.
        flow = np.r_[x1[:, 0] - x0[:, 0], x1[:, 1] - x0[:, 1]]
        zero = np.zeros_like(inv_z)
        J = np.r_[np.c_[-inv_z, zero, x1[:, 0] * inv_z], np.c_[zero, -inv_z, x1[:, 1] * inv_z]]
        f_scale = self.config.translation_f_scale_px / self.K[0, 0]
        start = np.linalg.lstsq(J, flow, rcond=None)[0]  # from the plain fit: 3 steps instead of 15
        fit = least_squares(lambda t: flow - J @ t, start, jac=lambda t: -J, loss="soft_l1", f_scale=f_scale)
        if not fit.success or not np.all(np.isfinite(fit.x)):
            return None
        # A flow that no single translation explains (features lost on an overexposed wall close to
        # the tip, mistracks) gives a t_z with no meaning: seen on procedure 304, with the true depth,
        # a cue of 0 +- 1 mm/s for 2 s while the tip went on at 5 mm/s, the residuals' robust spread
        # 3-6 px against about 1 elsewhere. No cue then, rather than a wrong one.
        spread_px = 1.4826 * float(np.median(np.abs(fit.fun))) * self.K[0, 0]  # fun: flow - J t
        if spread_px > self.config.max_fit_spread_px:
            return None
        return float(fit.x[2] / dt)

    def _derotate(self, pts: np.ndarray, R_cur_prev: np.ndarray) -> np.ndarray:
        """Where each point would be after the rotation alone (the infinite homography K R K^-1):
        there its radial motion starts."""
        H = self.K @ R_cur_prev @ np.linalg.inv(self.K)
        q = np.c_[pts, np.ones(len(pts))] @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):  # a point turned to infinity: not finite
            return q[:, :2] / q[:, 2:3]

    def _rotation_from_depth(self, p0: np.ndarray, z: np.ndarray, p1: np.ndarray) -> np.ndarray | None:
        """R_cur_prev from PnP: the earlier frame's features back-projected with their depth, seen again.

        Its translation is left alone (it is poorly separated from the depth
        errors), but its rotation is sharp: 0.04 deg median error on seed 0
        against 0.2-0.3 deg for the VO's frame-to-frame rotation, which matters
        when insertion moves features by a pixel or two per frame.
        """
        X = np.c_[p0, np.ones(len(p0))] @ np.linalg.inv(self.K).T * z[:, None]
        ok, rvec, _, inliers = cv2.solvePnPRansac(
            X, p1, self.K, None, iterationsCount=100, reprojectionError=1.0, flags=cv2.SOLVEPNP_ITERATIVE
        )
        if not ok or inliers is None or len(inliers) < self.config.min_rotation_inliers:
            return None
        return cv2.Rodrigues(rvec)[0]
