"""The vanishing-point heading, exactly as the paper's equations state it.

For each lumen box B_i on the depth map D of the same frame:

1. the depth sub-map D_i inside the box (clipped to the image);
2. Omega_i: its pixels deeper than the box's 80th percentile of depth;
3. the refined centre (u_i, v_i): the centroid of Omega_i;
4. the ray r_i = K^-1 [u_i, v_i, 1] / |K^-1 [u_i, v_i, 1]|;
5. the weight w_i = 1 / (eps + median(D_i)), which favours closer lumens;

then d = sum w_i r_i / |sum w_i r_i|, theta = atan2(d_x, d_z) and
phi = atan2(d_y, d_z), all in the camera frame (OpenCV: z forward).

The lead lumen (:func:`lead_lumen`) is the lumen the scope is going into: at a bifurcation the
motion goes into one child, not between two. It is the lumen nearest the optical axis, because
the scope is steered into the airway it enters. Other cues were measured and not kept. On sim
seeds 10-13 (2,400 frames; where two or more lumens are seen, the right one is the lumen whose ray
is nearest the path's direction), the nearest-to-axis lumen is right on 72 % of the frames at a
carina, 93 % near the wall and 68 % on the approach; adding the box's growth (looming) gave 57 %,
78 % and 61 %; the track's age 72 % or less at the carina; a hysteresis between leads 55 %; the
angle's trend extrapolated 0.3-2 s ahead 58-72 %. The heading itself stays the paper's weighted
mean by default (``lead_boost`` 1): with the lead's weight tripled its p90 against the path rose
from 14.3 to 18.4 degrees (worse on the approach, where the path runs between two openings),
while a lead picked by the truth would have lowered it to 10.4. A better lead rule is worth
that much; this one is right too rarely (``bench heading`` reports both rows).

Two notes on reading the paper. Its heading angles are these camera-frame
tangent angles, not the body-frame (phi, theta) of its kinematic model and
observer (theta = arccos d_x there, with x forward); the two agree only to
first order near the optical axis, so the observer is fed the direction
vector, rotated into the world frame, and never these angles. And eps only
guards a zero median: the paper says eps << 1, in the depth map's unit (mm).
"""

from __future__ import annotations

import dataclasses

import numpy as np

DEEP_PERCENTILE = 80.0
EPS_MM = 1e-3


@dataclasses.dataclass(frozen=True)
class LumenRay:
    track_id: int
    centre_uv: tuple[float, float]  # refined centre, px
    ray_cam: np.ndarray  # unit ray, camera frame
    weight: float  # 1 / (eps + median depth in the box), 1/mm


@dataclasses.dataclass(frozen=True)
class HeadingEstimate:
    valid: bool
    d_cam: np.ndarray
    theta: float
    phi: float
    rays: tuple[LumenRay, ...]
    lead_track_id: int | None = None  # the lumen the scope is going into (lead_lumen), if any


def lumen_ray(
    depth_mm: np.ndarray,
    box_xyxy: np.ndarray,
    K: np.ndarray,
    track_id: int = 0,
    percentile: float = DEEP_PERCENTILE,
    eps_mm: float = EPS_MM,
) -> LumenRay | None:
    """The refined centre, ray and weight of one box; None if the box holds no valid depth."""
    h, w = depth_mm.shape
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=np.float64)
    c1, r1 = int(np.clip(np.floor(x1), 0, w)), int(np.clip(np.floor(y1), 0, h))
    c2, r2 = int(np.clip(np.ceil(x2), 0, w)), int(np.clip(np.ceil(y2), 0, h))
    if c2 <= c1 or r2 <= r1:
        return None
    sub = depth_mm[r1:r2, c1:c2]
    valid = np.isfinite(sub) & (sub > 0)
    if not valid.any():
        return None
    values = sub[valid]
    threshold = np.percentile(values, percentile)
    deep = valid & (sub > threshold)
    if not deep.any():  # a flat box: every pixel sits at the threshold
        deep = valid & (sub >= threshold)
    rows, cols = np.nonzero(deep)
    u, v = c1 + cols.mean(), r1 + rows.mean()
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))
    return LumenRay(
        track_id, (float(u), float(v)), ray / np.linalg.norm(ray), 1.0 / (eps_mm + float(np.median(values)))
    )


def lead_lumen(rays: tuple[LumenRay, ...]) -> LumenRay | None:
    """The lumen the scope is going into: the one whose ray is nearest the optical axis."""
    return max(rays, key=lambda r: r.ray_cam[2]) if rays else None


def weighted_direction(rays: tuple[LumenRay, ...], lead: LumenRay | None, lead_boost: float) -> np.ndarray:
    """The unit mean of non-empty ``rays`` by their weights, ``lead``'s (one of them) times ``lead_boost``."""
    total = sum(r.weight * (lead_boost if r is lead else 1.0) * r.ray_cam for r in rays)
    assert isinstance(total, np.ndarray)  # rays is not empty, so not sum's start (0)
    return total / np.linalg.norm(total)


def vanishing_heading(
    depth_mm: np.ndarray,
    boxes_xyxy: np.ndarray,
    K: np.ndarray,
    track_ids: np.ndarray | None = None,
    lead_boost: float = 1.0,
) -> HeadingEstimate:
    """The weighted mean of the lumens' rays, the lead's weight times ``lead_boost`` (1: the paper's
    mean); invalid (not made up) when no lumen gives a ray."""
    if not (np.isfinite(lead_boost) and lead_boost > 0):
        raise ValueError(f"lead_boost must be finite and positive, got {lead_boost}")
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    ids = np.arange(len(boxes)) if track_ids is None else np.asarray(track_ids)
    rays = tuple(
        r
        for r in (lumen_ray(depth_mm, b, K, int(i)) for b, i in zip(boxes, ids, strict=True))
        if r is not None
    )
    if not rays:
        return HeadingEstimate(False, np.zeros(3), 0.0, 0.0, ())
    lead = lead_lumen(rays)
    assert lead is not None  # rays is not empty
    d = weighted_direction(rays, lead, lead_boost)
    theta, phi = float(np.arctan2(d[0], d[2])), float(np.arctan2(d[1], d[2]))
    return HeadingEstimate(True, d, theta, phi, rays, lead.track_id)
