"""The vanishing-point heading, exactly as the paper's equations state it (:func:`vanishing_heading`).

See docs/decisions.md, "The heading's lead lumen: the one nearest the optical axis" and "The heading
stays the paper's weighted mean".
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
    half_angle_rad: float = float("nan")  # the box's angular half-extent (box_half_angle)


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
    """The refined centre, ray and weight of one box; None if the box holds no valid depth.

    For the lumen box B_i on the depth map D of the same frame:

    1. the depth sub-map D_i inside the box (clipped to the image);
    2. Omega_i: its pixels deeper than the box's 80th percentile of depth;
    3. the refined centre (u_i, v_i): the centroid of Omega_i;
    4. the ray r_i = K^-1 [u_i, v_i, 1] / |K^-1 [u_i, v_i, 1]|;
    5. the weight w_i = 1 / (eps + median(D_i)), which favours closer lumens.

    eps only guards a zero median: the paper says eps << 1, in the depth map's unit (mm).
    """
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
        track_id,
        (float(u), float(v)),
        ray / np.linalg.norm(ray),
        1.0 / (eps_mm + float(np.median(values))),
        box_half_angle(box_xyxy, K),
    )


def box_half_angle(box_xyxy: np.ndarray, K: np.ndarray) -> float:
    """Half the angle a box spans, rad: between the rays through the midpoints of its left and right
    sides, or of its top and bottom, whichever is wider.

    An opening of radius r at distance D spans about atan(r / D) whichever way it is seen from
    (seen obliquely it narrows across, not along, its longer side), so with the map's radius the
    box's size tells how far the opening is, without the depth network's scale.
    """
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=np.float64)
    xm, ym = (x1 + x2) / 2, (y1 + y2) / 2
    ends = np.linalg.solve(K, np.array([[x1, ym, 1.0], [x2, ym, 1.0], [xm, y1, 1.0], [xm, y2, 1.0]]).T).T
    ends /= np.linalg.norm(ends, axis=1, keepdims=True)
    across = float(np.arccos(np.clip(ends[0] @ ends[1], -1.0, 1.0)))
    down = float(np.arccos(np.clip(ends[2] @ ends[3], -1.0, 1.0)))
    return max(across, down) / 2


def lead_lumen(rays: tuple[LumenRay, ...]) -> LumenRay | None:
    """The lumen the scope is going into: the one whose ray is nearest the optical axis.

    At a bifurcation the motion goes into one child, not between two; the lumen nearest the
    optical axis is the lead because the scope is steered into the airway it enters.
    """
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
    mean); invalid (not made up) when no lumen gives a ray.

    With each box's ray r_i and weight w_i (:func:`lumen_ray`), d = sum w_i r_i / |sum w_i r_i|,
    theta = atan2(d_x, d_z) and phi = atan2(d_y, d_z), all in the camera frame (OpenCV: z forward).

    The paper's heading angles are these camera-frame tangent angles, not the body-frame
    (phi, theta) of its kinematic model and observer (theta = arccos d_x there, with x forward);
    the two agree only to first order near the optical axis, so the observer is fed the direction
    vector, rotated into the world frame, and never these angles.
    """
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
