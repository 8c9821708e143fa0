"""A procedural bronchial tree from airway morphometry (Weibel / Horsfield-style rules), in mm.

:class:`TreeParams` holds the rules with their source ranges; :func:`generate_tree` grows a tree
from them that never intersects itself.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from shared.geometry import unit

MIN_RADIUS_MM = 0.8


@dataclasses.dataclass(frozen=True)
class TreeParams:
    """The morphometry rules, each with its source range:

    - trachea 16-20 mm across (adult), along +x from the origin: the paper's
      inertial frame O sits at the entry of the trachea with x along the scope;
    - every branch splits into a major and a minor child (asymmetric dichotomy,
      Horsfield): diameter ratios about 0.80-0.86 and 0.68-0.78 (Weibel's mean
      is 2^(-1/3) = 0.79); branching angles about 22-35 and 40-60 degrees;
    - branch length about 3 diameters (Weibel's L/D of about 3; the trachea is
      longer, 4-5 diameters);
    - the bifurcation plane turns about 90 degrees each generation (Weibel's
      rotation), with jitter;
    - the right main bronchus is the wider and steeper of the two.
    """

    generations: int = 7  # generation 0 is the trachea; 7 gives generations 0..6
    trachea_diameter_mm: tuple[float, float] = (16.0, 20.0)
    trachea_length_diameters: tuple[float, float] = (4.0, 5.0)
    length_diameters: tuple[float, float] = (2.5, 3.5)
    major_ratio: tuple[float, float] = (0.80, 0.86)
    minor_ratio: tuple[float, float] = (0.68, 0.78)
    major_angle_deg: tuple[float, float] = (22.0, 35.0)
    minor_angle_deg: tuple[float, float] = (40.0, 60.0)
    plane_rotation_deg: tuple[float, float] = (70.0, 110.0)
    taper: float = 0.93  # end radius / start radius within a branch


@dataclasses.dataclass(frozen=True, eq=False)
class Branch:
    id: int
    parent: int | None
    generation: int
    start: np.ndarray  # mm, world
    end: np.ndarray  # mm, world
    radius_start_mm: float
    radius_end_mm: float
    lobe: str
    children: tuple[int, ...] = ()

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        return unit(self.end - self.start)

    def radius_at(self, t: float | np.ndarray) -> float | np.ndarray:
        return self.radius_start_mm + (self.radius_end_mm - self.radius_start_mm) * np.clip(t, 0, 1)


@dataclasses.dataclass(frozen=True, eq=False)
class AirwayTree:
    branches: tuple[Branch, ...]
    seed: int | None = None

    def __getitem__(self, branch_id: int) -> Branch:
        return self.branches[branch_id]

    def __len__(self) -> int:
        return len(self.branches)

    @property
    def leaves(self) -> list[Branch]:
        return [b for b in self.branches if not b.children]

    def path_to(self, branch_id: int) -> list[int]:
        """Branch ids from the trachea down to ``branch_id``."""
        path = [branch_id]
        while self.branches[path[-1]].parent is not None:
            path.append(self.branches[path[-1]].parent)
        return path[::-1]

    def is_ancestor(self, ancestor: int, branch_id: int) -> bool:
        """True when ``branch_id`` is ``ancestor`` or lies in its subtree."""
        b: int | None = branch_id
        while b is not None:
            if b == ancestor:
                return True
            b = self.branches[b].parent
        return False

    @classmethod
    def from_segments(
        cls, segments: list[tuple[np.ndarray, np.ndarray, float, float, int | None]]
    ) -> AirwayTree:
        """A tree from (start, end, radius_start, radius_end, parent index) rows, in any order."""
        children: dict[int, list[int]] = {i: [] for i in range(len(segments))}
        for i, (*_, parent) in enumerate(segments):
            if parent is not None:
                children[parent].append(i)
        branches = []
        for i, (start, end, r0, r1, parent) in enumerate(segments):
            generation, up = 0, parent
            while up is not None:  # a parent may come after its child, so walk up
                generation, up = generation + 1, segments[up][4]
            branches.append(
                Branch(
                    i,
                    parent,
                    generation,
                    np.asarray(start, float),
                    np.asarray(end, float),
                    float(r0),
                    float(r1),
                    "unknown",
                    tuple(children[i]),
                )
            )
        return cls(tuple(branches))

    def lobes(self) -> list[str]:
        return sorted({b.lobe for b in self.branches if b.lobe not in ("trachea", "RMB", "LMB", "BI")})

    def stats(self) -> dict:
        gens = np.array([b.generation for b in self.branches])
        diam = np.array([2 * b.radius_start_mm for b in self.branches])
        angles = []
        for b in self.branches:
            if b.parent is not None:
                cos = float(np.dot(b.direction, self.branches[b.parent].direction))
                angles.append(math.degrees(math.acos(np.clip(cos, -1, 1))))
        per_gen = {
            int(g): {
                "branches": int((gens == g).sum()),
                "diameter_mm_mean": float(diam[gens == g].mean()),
                "diameter_mm_min": float(diam[gens == g].min()),
                "diameter_mm_max": float(diam[gens == g].max()),
            }
            for g in np.unique(gens)
        }
        ratios = [
            self.branches[b.id].radius_start_mm / self.branches[b.parent].radius_start_mm
            for b in self.branches
            if b.parent is not None
        ]
        lengths = [b.length_mm / (2 * b.radius_start_mm) for b in self.branches if b.parent is not None]
        return {
            "branches": len(self.branches),
            "leaves": len(self.leaves),
            "generations": int(gens.max()) + 1,
            "per_generation": per_gen,
            "branch_angle_deg": {"min": min(angles), "mean": float(np.mean(angles)), "max": max(angles)},
            "diameter_ratio": {"min": min(ratios), "mean": float(np.mean(ratios)), "max": max(ratios)},
            "length_over_diameter": {
                "min": min(lengths),
                "mean": float(np.mean(lengths)),
                "max": max(lengths),
            },
        }


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Shortest distance between segments p0-p1 and q0-q1 (sampled; exact enough for clearance)."""
    s = np.linspace(0, 1, 24)[:, None]
    a = p0 + s * (p1 - p0)
    b = q0 + s * (q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of v about a unit axis."""
    axis = unit(axis)
    return (
        v * math.cos(angle)
        + np.cross(axis, v) * math.sin(angle)
        + axis * np.dot(axis, v) * (1 - math.cos(angle))
    )


def _child_lobe(parent: Branch, major: bool) -> str:
    table = {
        ("trachea", True): "RMB",
        ("trachea", False): "LMB",
        ("RMB", True): "BI",
        ("RMB", False): "RUL",
        ("BI", True): "RLL",
        ("BI", False): "RML",
        ("LMB", True): "LLL",
        ("LMB", False): "LUL",
    }
    return table.get((parent.lobe, major), parent.lobe)


def generate_tree(seed: int, params: TreeParams = TreeParams()) -> AirwayTree:
    """The tree of ``seed`` under ``params``' rules (:class:`TreeParams`).

    A child that would cut into an existing branch (other than its parent and
    sibling) is re-planned with another plane rotation, then shortened, then
    dropped, so the tree never intersects itself.
    """
    rng = np.random.default_rng(seed)
    u = lambda lo_hi: float(rng.uniform(*lo_hi))  # noqa: E731 - a local shorthand

    d0 = u(params.trachea_diameter_mm)
    trachea = dict(
        id=0,
        parent=None,
        generation=0,
        start=np.zeros(3),
        end=np.array([d0 * u(params.trachea_length_diameters), 0, 0]),
        radius_start_mm=d0 / 2,
        radius_end_mm=d0 / 2 * params.taper,
        lobe="trachea",
        children=[],
    )
    nodes = [trachea]
    # The first bifurcation plane: the y axis is "right" for the main bronchi.
    planes = {0: np.array([0.0, 0.0, 1.0])}  # normal of the bifurcation plane at each branch's end
    frontier = [0]
    while frontier:
        parent_id = frontier.pop(0)
        parent = nodes[parent_id]
        if parent["generation"] + 1 >= params.generations:
            continue
        direction = unit(parent["end"] - parent["start"])
        normal = planes[parent_id]
        r_parent = parent["radius_end_mm"]
        for major in (True, False):
            ratio = u(params.major_ratio if major else params.minor_ratio)
            angle = math.radians(u(params.major_angle_deg if major else params.minor_angle_deg))
            radius = max(MIN_RADIUS_MM, parent["radius_start_mm"] * ratio)
            length = 2 * radius * u(params.length_diameters)
            side = 1.0 if major else -1.0
            placed = None
            for attempt in range(6):
                # Try the planned plane first, then turned ones, then shorter branches.
                turn = 0.0 if attempt == 0 else rng.uniform(-math.pi / 2, math.pi / 2)
                plane_normal = _rotate(normal, direction, turn)
                child_dir = _rotate(direction, plane_normal, side * angle)
                scale = 1.0 if attempt < 4 else 0.6
                start = parent["end"] - direction * min(
                    r_parent * 0.5, 0.25 * np.linalg.norm(parent["end"] - parent["start"])
                )
                end = start + child_dir * length * scale
                if _clear(nodes, parent_id, start, end, radius):
                    placed = (start, end, plane_normal)
                    break
            if placed is None:
                continue
            start, end, plane_normal = placed
            child_id = len(nodes)
            lobe = _child_lobe(Branch(**{**parent, "children": ()}), major)
            nodes.append(
                dict(
                    id=child_id,
                    parent=parent_id,
                    generation=parent["generation"] + 1,
                    start=start,
                    end=end,
                    radius_start_mm=radius,
                    radius_end_mm=max(MIN_RADIUS_MM, radius * params.taper),
                    lobe=lobe,
                    children=[],
                )
            )
            parent["children"].append(child_id)
            rot = math.radians(u(params.plane_rotation_deg))
            planes[child_id] = _rotate(plane_normal, unit(end - start), rot)
            frontier.append(child_id)
    branches = tuple(Branch(**{**n, "children": tuple(n["children"])}) for n in nodes)
    return AirwayTree(branches, seed)


# Extra clearance between unrelated branches, in mm, so their walls stay apart.
CLEARANCE_MM = 1.5


def _clear(nodes: list[dict], parent_id: int, start: np.ndarray, end: np.ndarray, radius: float) -> bool:
    family = {parent_id, *nodes[parent_id]["children"]}
    grandparent = nodes[parent_id]["parent"]
    if grandparent is not None:
        family.add(grandparent)
    for n in nodes:
        if n["id"] in family:
            continue
        need = radius + n["radius_start_mm"] + CLEARANCE_MM
        # Cheap rejection on bounding spheres before the segment distance.
        mid_a, mid_b = (start + end) / 2, (n["start"] + n["end"]) / 2
        half = np.linalg.norm(end - start) / 2 + np.linalg.norm(n["end"] - n["start"]) / 2
        if np.linalg.norm(mid_a - mid_b) > half + need:
            continue
        if segment_distance(start, end, n["start"], n["end"]) < need:
            return False
    return True
