"""Place recognition for loop closure: has the scope been here before, and where was it then?

:class:`PlaceRecognizer` makes places (:class:`Place`) of frames and recognises a query among them
(see docs/decisions.md, "Place recognition: KLT on local contrast, not descriptors").
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from services.vo.features import local_contrast, sample_depth, track_klt
from shared.geometry import rotation_angle

THUMBNAIL_PX = 16


@dataclasses.dataclass(frozen=True)
class PlaceConfig:
    shortlist: int = 3  # places verified per query, best thumbnails first
    corners: int = 400
    contrast_sigma_px: float = 8.0
    fb_max_px: float = 1.0
    pnp_ransac_px: float = 2.0
    min_inliers: int = 30
    max_offset_mm: float = 10.0
    max_turn_deg: float = 30.0


@dataclasses.dataclass(eq=False)  # a place is itself: two with the same arrays are still two places
class Place:
    """A keyframe kept for good: a small thumbnail of the frame (its global descriptor), its corners
    on the image's local contrast, and, once its own depth map arrives, their 3D points in its camera.
    """

    seq: int
    t_s: float
    thumbnail: np.ndarray  # (THUMBNAIL_PX**2,) float32, zero mean, unit norm
    contrast: np.ndarray  # the frame's local contrast, uint8, what KLT tracks on
    corners: np.ndarray  # (N, 2) float32 px
    points_cam: np.ndarray | None = None  # (N, 3) mm in the place's camera, NaN where no depth


@dataclasses.dataclass(frozen=True)
class Recognition:
    place: Place
    T_place_query: np.ndarray  # (4, 4) the query camera in the place's camera, mm
    inliers: int


def thumbnail(gray: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """The global descriptor: the frame at 16x16, valid pixels only, zero mean and unit norm."""
    g = gray.astype(np.float32)
    if mask is not None and mask.shape == g.shape:
        g = np.where(mask > 0, g, float(g[mask > 0].mean()) if (mask > 0).any() else 0.0)
    t = cv2.resize(g, (THUMBNAIL_PX, THUMBNAIL_PX), interpolation=cv2.INTER_AREA).ravel()
    t -= t.mean()
    return t / (float(np.linalg.norm(t)) + 1e-9)


class PlaceRecognizer:
    """``make_place(...)`` from a frame; ``set_depth(place, depth)``; ``recognise(query, places)``.

    A query frame is compared with the older places in two steps:

    1. **Shortlist** by the thumbnail (16x16 grey, zero mean, unit norm; the dot
       product). At this size it sees the lumens' layout and the shading, not the
       texture: two views of one carina from nearly one pose look alike, and a
       carina of another airway usually does not.
    2. **Verify** each shortlisted place geometrically: its corners are tracked
       into the query by pyramidal KLT (forward-backward checked) and the query's
       pose against the place's 3D points is found by PnP with RANSAC. A place is
       recognised when at least ``min_inliers`` points agree, within
       ``max_offset_mm`` and ``max_turn_deg`` of the place (a revisit is near and
       looks the same way; a larger offset would be a match across the airway).

    KLT's limit is the same as its strength: it only recognises views taken from nearly the same
    pose, which is what a retraction and a re-advance give.
    """

    def __init__(self, K: np.ndarray, config: PlaceConfig | None = None) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.config = config or PlaceConfig()
        self.mask: np.ndarray | None = None  # where corners may be found (uint8, 255); None: anywhere

    def make_place(self, seq: int, t_s: float, gray: np.ndarray, valid: np.ndarray | None) -> Place:
        c = self.config
        contrast = local_contrast(gray, c.contrast_sigma_px)
        mask = self.mask if self.mask is not None and self.mask.shape == gray.shape else None
        found = cv2.goodFeaturesToTrack(contrast, c.corners, 0.01, 7, mask=mask, blockSize=7)
        corners = np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)
        return Place(seq, t_s, thumbnail(gray, valid), contrast, corners)

    def set_depth(self, place: Place, depth_mm: np.ndarray) -> None:
        """The place's own depth map: its corners become 3D points, and the place can be recognised."""
        z = sample_depth(depth_mm, place.corners)
        z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
        uv = place.corners.astype(np.float64)
        rays = np.c_[(uv[:, 0] - self.K[0, 2]) / self.K[0, 0], (uv[:, 1] - self.K[1, 2]) / self.K[1, 1]]
        place.points_cam = np.c_[rays, np.ones(len(uv))] * z[:, None]

    def shortlist(self, query: Place, places: list[Place]) -> list[Place]:
        ready = [p for p in places if p.points_cam is not None]
        if not ready:
            return []
        similarity = np.array([p.thumbnail for p in ready]) @ query.thumbnail
        best = np.argsort(-similarity)[: self.config.shortlist]
        return [ready[k] for k in best]

    def recognise(self, query: Place, places: list[Place]) -> Recognition | None:
        """The shortlisted place that the query's view agrees with best, if any agrees well enough."""
        best = None
        for place in self.shortlist(query, places):
            found = self.verify(query, place)
            if found is not None and (best is None or found.inliers > best.inliers):
                best = found
        return best

    def verify(self, query: Place, place: Place) -> Recognition | None:
        c = self.config
        if place.points_cam is None or len(place.corners) < c.min_inliers:
            return None
        tracked, ok = track_klt(place.contrast, query.contrast, place.corners, c.fb_max_px)
        ok &= np.isfinite(place.points_cam).all(axis=1)
        if ok.sum() < c.min_inliers:
            return None
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            place.points_cam[ok],
            tracked[ok].astype(np.float64),
            self.K,
            None,
            iterationsCount=200,
            reprojectionError=c.pnp_ransac_px,
            confidence=0.999,
        )
        if not found or inliers is None or len(inliers) < c.min_inliers:
            return None
        T_query_place = np.eye(4)
        T_query_place[:3, :3], T_query_place[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        T_place_query = np.linalg.inv(T_query_place)
        turn_deg = np.degrees(rotation_angle(T_place_query[:3, :3]))
        if np.linalg.norm(T_place_query[:3, 3]) > c.max_offset_mm or turn_deg > c.max_turn_deg:
            return None
        return Recognition(place, T_place_query, len(inliers))
