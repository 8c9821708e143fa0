"""One join's inputs as the estimator's measurements: the paper's ``p_m``, ``d_m`` and ``v_tilde``.

- ``p_m``: the VO position, only while the VO says it is tracking;
- ``d_m``: the heading's camera-frame direction, rotated into the world with the VO's orientation of
  the same frame, ``d_world = R_world_cam(VO) d_cam``; while the VO is not tracking, with the last
  orientation it gave (the camera is taken not to have turned since);
- ``v_tilde``: one looming cue, chosen by ``speed_cue`` (the depth-aware ``speed_mm_s`` by
  default, the paper's ``rho_dot_median`` if asked).

A measurement that is not finite, or beyond ``MAX_MEASUREMENT`` (1 km, or 1 km/s: no VO or
looming cue means that), or a heading behind the camera (``d_cam`` z <= 0: every ray through the
image has z > 0, so every vanishing direction does), is invalid and left out; one bad input never
drops the others. (One such heading once set the estimate exactly opposite the true direction,
where the gradient law has no gradient, and it never turned back.)
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from services.observer.join import Joined
from shared.messages import TrackingState

SpeedCue = Literal["speed_mm_s", "rho_dot_median", "rho_rate_median"]
MAX_MEASUREMENT = 1e6  # |p_m| components (mm) and |v_tilde| beyond this are not measurements


@dataclasses.dataclass
class Measurements:
    p_m: np.ndarray | None
    d_m: np.ndarray | None
    v_tilde: float | None
    R_world_cam: np.ndarray  # the VO's orientation of this frame, or the last one it gave
    invalid: int  # inputs dropped as unusable


def measurements_of(joined: Joined, R_world_cam: np.ndarray, speed_cue: SpeedCue) -> Measurements:
    """``R_world_cam``: the VO's last tracked orientation before this frame."""
    invalid = 0
    p_m = None
    if joined.vo is not None and joined.vo.state is TrackingState.TRACKING:
        p_m = joined.vo.T_world_cam[:3, 3]
        R_world_cam = joined.vo.T_world_cam[:3, :3]
    d_m = None
    if joined.heading is not None and joined.heading.valid:
        if joined.heading.d_cam[2] > 0:
            d_m = R_world_cam @ joined.heading.d_cam
        else:  # behind the camera: no ray through the image has z <= 0, so no vanishing point does
            invalid += 1
    v_tilde = None
    if joined.looming is not None and joined.looming.valid:
        v_tilde = getattr(joined.looming, speed_cue)

    if p_m is not None and not (np.isfinite(p_m).all() and np.abs(p_m).max() <= MAX_MEASUREMENT):
        p_m, invalid = None, invalid + 1
    if d_m is not None and not (np.isfinite(d_m).all() and np.linalg.norm(d_m) > 1e-9):
        d_m, invalid = None, invalid + 1
    if v_tilde is not None and not (np.isfinite(v_tilde) and abs(v_tilde) <= MAX_MEASUREMENT):
        v_tilde, invalid = None, invalid + 1
    return Measurements(p_m, d_m, v_tilde, R_world_cam, invalid)
