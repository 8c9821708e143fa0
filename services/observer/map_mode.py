"""The observer's map-aided mode: the map-aided estimator stepped on each fused frame's measurements,
and its answer as a :class:`~shared.messages.MapPose`, with the route to a target.

The observer joins a frame's VO pose, heading and looming cue once; with ``--airway`` it hands the
same join to :class:`MapNavigator` as well, so the map-free estimate (the paper's observer, in the
VO's world) and the map-aided one (in the map's frame) come from the same measurements, and both
go out on the same ``state`` message. Pure: no Zenoh, no torch.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from services.observer.map_localiser import MapEstimate, MapLocaliser, MapLocaliserConfig, Registration
from shared.airway_map import AirwayMap
from shared.messages import Heading, Looming, MapPose, MapStatus, TrackingState, VoPose


@dataclasses.dataclass(frozen=True)
class Target:
    """A point the bronchoscopist is heading for (a nodule), in map coordinates, and where the airway
    comes closest to it: the branch and the distance along it."""

    point_mm: np.ndarray
    branch_id: int
    s_mm: float

    @classmethod
    def in_map(cls, airway: AirwayMap, point_mm) -> Target:
        point = np.asarray(point_mm, dtype=np.float64).reshape(3)
        branch, s, _distance = airway.nearest(point[None])
        return cls(point, int(branch[0]), float(s[0]))


def attach_s_mm(airway: AirwayMap, child_id: int) -> float:
    """Where a child branch leaves its parent: the arc length on the parent nearest the child's start."""
    parent_id = airway[child_id].parent
    if parent_id is None:
        raise ValueError(f"branch {child_id} is the root: it leaves no parent")
    parent = airway[parent_id]
    points = parent.points_mm
    start = airway[child_id].points_mm[0]
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    t = np.clip(np.einsum("ij,ij->i", start - points[:-1], seg) / np.maximum(lengths**2, 1e-12), 0.0, 1.0)
    distances = np.linalg.norm(points[:-1] + t[:, None] * seg - start, axis=1)
    k = int(np.argmin(distances))
    return float(np.concatenate([[0.0], np.cumsum(lengths)])[k] + t[k] * lengths[k])


def route(airway: AirwayMap, branch_id: int, s_mm: float, target: Target) -> tuple[list[int], float]:
    """The branches from (branch, s) to the target's branch and the distance along the centreline, mm.

    Up the tree a hop goes to the branch's start and on in the parent from where the branch leaves
    it; down the tree, from where the child leaves to the child's start.
    """
    path = airway.path(branch_id, target.branch_id)
    distance, s = 0.0, s_mm
    for here, there in zip(path, path[1:], strict=False):
        if airway[here].parent == there:  # up: back to this branch's start, then where it leaves the parent
            distance += s
            s = attach_s_mm(airway, here)
        else:  # down: along to where the child leaves, then into it from its start
            distance += abs(attach_s_mm(airway, there) - s)
            s = 0.0
    return path, distance + abs(target.s_mm - s)


class MapNavigator:
    """``step(t_s, vo, heading, looming, speed_cue) -> MapPose`` once per fused frame."""

    def __init__(
        self,
        airway: AirwayMap,
        target_mm=None,
        config: MapLocaliserConfig | None = None,
        registration: Registration | None = None,
        seed: int = 0,
    ) -> None:
        self.airway = airway
        self.config = config or MapLocaliserConfig()
        self.localiser = MapLocaliser(airway, self.config, registration, seed)
        self.target = None if target_mm is None else Target.in_map(airway, target_mm)

    def step(
        self,
        t_s: float,
        vo: VoPose | None,
        heading: Heading | None,
        looming: Looming | None,
        speed_cue: str = "speed_mm_s",
    ) -> MapPose:
        """The joined inputs of one frame; each may be None (missing), and unusable ones count as missing."""
        tracked = vo if vo is not None and vo.state is TrackingState.TRACKING else None
        T_vo = None if tracked is None else tracked.T_world_cam
        d_cam = heading.d_cam if heading is not None and heading.valid else None
        rays = heading.rays_cam if heading is not None else np.zeros((0, 3))
        ids = heading.track_ids if heading is not None else np.zeros(0, dtype=np.int64)
        weights = heading.weights if heading is not None else np.zeros(0)
        speed = getattr(looming, speed_cue) if looming is not None and looming.valid else None
        inliers = None if tracked is None else tracked.n_inliers
        sizes = heading.half_angles_rad if heading is not None else None
        estimate = self.localiser.update(t_s, T_vo, d_cam, rays, ids, weights, speed, inliers, sizes)
        return self.map_pose(estimate)

    def map_pose(self, e: MapEstimate) -> MapPose:
        runner_up = e.runner_up_id if e.runner_up_id is not None and e.runner_up_confidence > 0 else None
        runner_up_p = 0.0 if runner_up is None else float(np.clip(e.runner_up_confidence, 0.0, 1.0))
        path: list[int] = []
        distance: float | None = None
        if self.target is not None:
            path, distance = route(self.airway, e.branch_id, e.s_mm, self.target)
        return MapPose(
            T_map_cam=e.T_map_cam,
            branch_id=e.branch_id,
            label=e.label,
            lobe=e.lobe,
            generation=e.generation,
            s_mm=float(e.s_mm),
            confidence=float(np.clip(e.confidence, 0.0, 1.0)),
            runner_up_id=runner_up,
            runner_up_label=None if runner_up is None else self.airway[runner_up].label,
            runner_up_confidence=runner_up_p,
            status=MapStatus(e.status),
            target_distance_mm=distance,
            target_path=np.asarray(path, dtype=np.int64),
        )

    def state_dict(self) -> dict:
        return self.localiser.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.localiser = MapLocaliser.from_state_dict(self.airway, state, self.config)
