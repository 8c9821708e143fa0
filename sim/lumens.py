"""Ground-truth lumen boxes: the image regions that look into distal airway openings.

:func:`lumen_boxes` holds the definition; the detector is trained on it and the tests check it.
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from sim.mesh import round_cone_distance
from sim.render import RenderResult
from sim.tree import AirwayTree


@dataclasses.dataclass(frozen=True)
class LumenLabelParams:
    far_radii: float = 3.0
    min_area: float = 0.002  # fraction of the image


@dataclasses.dataclass(frozen=True)
class LumenBox:
    branch_id: int
    box_xyxy: tuple[int, int, int, int]
    area_px: int
    depth_mm: float  # median ray length over the region

    @property
    def centre(self) -> tuple[float, float]:
        x1, y1, x2, y2 = self.box_xyxy
        return (x1 + x2) / 2, (y1 + y2) / 2

    def to_json(self) -> dict:
        return {
            "branch_id": self.branch_id,
            "box_xyxy": list(self.box_xyxy),
            "area_px": self.area_px,
            "depth_mm": round(self.depth_mm, 3),
        }


def branch_at(tree: AirwayTree, p: np.ndarray) -> int:
    """The branch a point is in: the one whose tube it is deepest inside (most negative distance)."""
    point = np.asarray(p, dtype=np.float64)[None]
    distances = [round_cone_distance(point, b)[0][0] for b in tree.branches]
    return tree.branches[int(np.argmin(distances))].id


@functools.lru_cache(maxsize=256)
def _entrance_table(tree: AirwayTree, camera_branch: int) -> np.ndarray:
    """For each branch id, its entrance as seen from ``camera_branch`` (-2: not ahead of the camera)."""
    table = np.full(len(tree) + 1, -2, dtype=np.int32)  # the extra slot maps pixel id -1
    table[camera_branch] = camera_branch
    for child in tree[camera_branch].children:
        for b in tree.branches:
            if tree.is_ancestor(child, b.id):
                table[b.id] = child
    return table


def _largest_component(mask: np.ndarray) -> np.ndarray | None:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


def _box(region: np.ndarray, ray_mm: np.ndarray, branch_id: int) -> LumenBox:
    ys, xs = np.nonzero(region)
    return LumenBox(
        branch_id,
        (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1),
        int(region.sum()),
        float(np.median(ray_mm[region])),
    )


def lumen_boxes(
    render: RenderResult,
    tree: AirwayTree | None,
    camera_branch: int | None,
    local_radius_mm: float,
    params: LumenLabelParams = LumenLabelParams(),
) -> list[LumenBox]:
    """The lumen boxes of one rendered frame, by this definition (the detector is trained on it and the
    tests check it):

    1. A pixel *looks deep* when its ray travels more than ``far_radii`` times the
       local lumen radius before it meets the wall: it is looking down an airway,
       not at the wall beside the camera.
    2. Each deep pixel is attributed to an *entrance*: with the camera in branch
       c, a pixel that sees a wall of child k of c, or of anything beyond k, belongs
       to k's entrance; one that sees c's own distal wall belongs to c.
    3. If any child entrance covers at least ``min_area`` of the image, each such
       child is a lumen, with its branch id: the openings past a bifurcation.
       Otherwise the current branch's far lumen is one lumen, with c's id.
    4. A lumen's box is the bounding box of the largest connected part of its
       region (x1, y1 inclusive; x2, y2 exclusive, in pixels).

    Without a centreline (an external mesh alone), every deep pixel belongs to
    one far lumen and each connected region large enough becomes a box with
    branch id -1.
    """
    ray = render.ray_mm
    deep = np.isfinite(ray) & (ray > params.far_radii * local_radius_mm)
    min_px = params.min_area * ray.size
    if tree is None or camera_branch is None:
        n, labels, stats, _ = cv2.connectedComponentsWithStats(deep.astype(np.uint8), connectivity=8)
        return [_box(labels == i, ray, -1) for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_px]
    entrance = _entrance_table(tree, camera_branch)[render.branch]  # pixel branch -1 -> last slot -> -2
    children = []
    for child in tree[camera_branch].children:
        region = _largest_component(deep & (entrance == child))
        if region is not None and region.sum() >= min_px:
            children.append(_box(region, ray, child))
    if children:
        return sorted(children, key=lambda b: b.box_xyxy[0])
    region = _largest_component(deep & (entrance >= 0))
    if region is None or region.sum() < min_px:
        return []
    return [_box(region, ray, camera_branch)]
