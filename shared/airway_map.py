"""The pre-operative airway map: centreline branches with radii and anatomical labels, and the lumen surface.

This is what a CT segmentation gives, and nothing else: geometry and labels,
never anything about where the scope will go. One type, :class:`AirwayMap`,
loaded the ways a user has one (listed on the class).

Only numpy and the standard library are imported here; trimesh and meshio
are imported inside the functions that read other surface formats.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shared.errors import ConfigError

log = logging.getLogger(__name__)

SCHEMA = "bronchovo.airway/1"
LOBES = ("RUL", "RML", "RLL", "LUL", "LLL")
NAMED = ("trachea", "RMB", "LMB", "BI", *LOBES)  # the labels the anatomy gives a name
UNKNOWN_LOBE = "unknown"
SURFACE_SUFFIX = ".surface.npz"

# A child must start within this of its parent's centreline: parent radius * 3 + 5 mm.
CHILD_GAP_RADII = 3.0
CHILD_GAP_MM = 5.0


class MapError(ConfigError):
    """An airway map that cannot be read or is inconsistent; the message names the file and what is wrong."""


@dataclasses.dataclass(frozen=True, eq=False)
class MapBranch:
    """One airway branch: its centreline from its start (at the parent's bifurcation) to its end."""

    id: int  # its index in AirwayMap.branches
    parent: int | None  # None only for the trachea (the root)
    children: tuple[int, ...]
    points_mm: np.ndarray  # (N, 3) float64, N >= 2, map frame, mm
    radii_mm: np.ndarray  # (N,) lumen radius at each point, mm, > 0
    label: str  # anatomical label, unique in the map ("trachea", "RMB", ..., "RLL.1.2")
    lobe: str  # "trachea", "RMB", "LMB", "BI", one of LOBES, or "unknown"
    generation: int  # trachea 0
    arc_mm: np.ndarray = dataclasses.field(init=False, repr=False)  # (N,) arc length at each point

    def __post_init__(self) -> None:
        points = np.array(self.points_mm, dtype=np.float64)
        radii = np.array(self.radii_mm, dtype=np.float64)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        for name, value in (("points_mm", points), ("radii_mm", radii), ("arc_mm", arc)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def length_mm(self) -> float:
        return float(self.arc_mm[-1])

    @property
    def start_mm(self) -> np.ndarray:
        return self.points_mm[0]

    @property
    def end_mm(self) -> np.ndarray:
        return self.points_mm[-1]


class AirwayMap:
    """A centreline tree with radii and labels, and optionally the lumen surface, in one frame (mm).

    Build one with :meth:`load`, :meth:`from_tree` or :meth:`from_json`; the
    constructor takes finished branches and checks that they form one tree.

    The ways a user has one:

    - ``airway.json`` (schema ``bronchovo.airway/1``), which ``bronchovo sim sequence``
      writes and :meth:`AirwayMap.save` writes; its surface, when there is one, sits
      beside it as an ``.npz`` (numpy only, so the cart PC reads it without trimesh);
    - the simulator's own tree (:meth:`AirwayMap.from_tree`);
    - the centreline JSON that ``sim --centreline`` reads;
    - centreline polylines as a CT segmentation tool exports them (OBJ line sets,
      legacy VTK ``LINES``), one path per leaf, whose shared prefixes are merged
      back into branches (:func:`branches_from_paths`).

    Units are millimetres. Each map names the frame of its coordinates
    (``frame``): ``"sim"`` for the simulator (trachea along +x from the origin,
    the right main bronchus toward +y), or a three-letter patient orientation
    such as ``"LPS"`` (3D Slicer's model files, DICOM) or ``"RAS"``, which is what
    the anatomical labelling needs to tell right from left and up from down
    (see :func:`anatomical_labels`).
    """

    def __init__(
        self,
        branches: Sequence[MapBranch],
        surface: tuple[np.ndarray, np.ndarray] | None = None,
        frame: str = "sim",
        source: str = "",
    ) -> None:
        self.branches: tuple[MapBranch, ...] = tuple(branches)
        self.frame = frame
        self.source = source
        self.surface = _checked_surface(surface, source) if surface is not None else None
        self._check()
        self._root = next(b.id for b in self.branches if b.parent is None)
        self._by_label = {b.label: b.id for b in self.branches}
        # Every centreline segment of every branch, flat, for vectorised nearest-point queries.
        a = [b.points_mm[:-1] for b in self.branches]
        d = [np.diff(b.points_mm, axis=0) for b in self.branches]
        self._seg_a = np.concatenate(a)
        self._seg_d = np.concatenate(d)
        self._seg_len = np.concatenate([np.diff(b.arc_mm) for b in self.branches])
        self._seg_s0 = np.concatenate([b.arc_mm[:-1] for b in self.branches])
        self._seg_branch = np.repeat(
            np.arange(len(self.branches)), [len(b.points_mm) - 1 for b in self.branches]
        )

    def _check(self) -> None:
        where = self.source or "<map>"
        if not self.branches:
            raise MapError(f"airway map {where}: no branches")
        n = len(self.branches)
        for i, b in enumerate(self.branches):
            if b.id != i:
                raise MapError(f"airway map {where}: branch {b.id} sits at index {i}; ids must be 0..{n - 1}")
            if b.parent is not None and not 0 <= b.parent < n:
                raise MapError(f"airway map {where}: branch {b.id}: parent {b.parent} does not exist")
            _check_geometry(b.points_mm, b.radii_mm, where, b.id)
        roots = [b.id for b in self.branches if b.parent is None]
        if len(roots) != 1:
            raise MapError(f"airway map {where}: expected one root (parent null), found {len(roots)}")
        for b in self.branches:
            expected = tuple(c.id for c in self.branches if c.parent == b.id)
            if sorted(b.children) != sorted(expected):
                raise MapError(f"airway map {where}: branch {b.id}: children {b.children} != {expected}")
        depth = _depths([b.parent for b in self.branches], where)
        for b in self.branches:
            if b.generation != depth[b.id]:
                raise MapError(
                    f"airway map {where}: branch {b.id}: generation {b.generation}, expected {depth[b.id]}"
                )
        labels = [b.label for b in self.branches]
        if len(set(labels)) != n:
            dup = sorted({x for x in labels if labels.count(x) > 1})
            raise MapError(f"airway map {where}: labels must be unique; repeated: {dup}")

    # --- the tree -----------------------------------------------------------------------------

    @property
    def root(self) -> int:
        """The trachea's id."""
        return self._root

    def __len__(self) -> int:
        return len(self.branches)

    def __getitem__(self, branch_id: int) -> MapBranch:
        return self.branches[branch_id]

    def __iter__(self) -> Iterator[MapBranch]:
        return iter(self.branches)

    def __repr__(self) -> str:
        surface = f", surface {len(self.surface[1])} faces" if self.surface is not None else ""
        return f"AirwayMap({len(self)} branches, frame {self.frame}{surface}, from {self.source or '?'})"

    @property
    def leaves(self) -> list[int]:
        return [b.id for b in self.branches if not b.children]

    def patient_right(self) -> np.ndarray | None:
        """The patient's right as a unit vector in the map's frame, or None when the map cannot say.

        From the frame's name where it gives patient directions (``"sim"``, ``"LPS"``,
        ``"RAS"``, ...), else from the main bronchi's labels (RMB's far end against
        LMB's). This is what lets the default registration use the view a clinician
        starts in (see ``services/observer/map_localiser.Registration.default``).
        """
        axes = frame_axes(self.frame)
        if axes is not None:
            return axes[0]
        if "RMB" not in self._by_label or "LMB" not in self._by_label:
            return None
        d = self.by_label("RMB").end_mm - self.by_label("LMB").end_mm
        norm = float(np.linalg.norm(d))
        return d / norm if norm > 1e-9 else None

    def by_label(self, label: str) -> MapBranch:
        try:
            return self.branches[self._by_label[label]]
        except KeyError:
            raise KeyError(f"no branch labelled {label!r} in {self.source or 'the map'}") from None

    def ancestors(self, branch_id: int) -> list[int]:
        """Branch ids from the root down to ``branch_id`` (root first, the branch itself last)."""
        out = [int(branch_id)]
        parent = self.branches[out[-1]].parent
        while parent is not None:
            out.append(parent)
            parent = self.branches[parent].parent
        return out[::-1]

    def path(self, from_id: int, to_id: int) -> list[int]:
        """Branch ids along the tree from one branch to another, both included: up to the common
        ancestor, then down."""
        up, down = self.ancestors(from_id), self.ancestors(to_id)
        k = 0
        while k < min(len(up), len(down)) and up[k] == down[k]:
            k += 1
        return up[k - 1 :][::-1] + down[k:]

    # --- geometry -----------------------------------------------------------------------------

    def point_at(self, branch_id: int, s_mm: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (..., 3), unit tangents (..., 3), radii (...)) at arc length ``s_mm`` along a branch.

        ``s_mm`` is clamped to [0, length]; points and radii are interpolated
        linearly on the polyline, the tangent is that of the segment.
        """
        b = self.branches[branch_id]
        s = np.clip(np.asarray(s_mm, dtype=np.float64), 0.0, b.length_mm)
        k = np.clip(np.searchsorted(b.arc_mm, s, side="right") - 1, 0, len(b.arc_mm) - 2)
        seg = b.arc_mm[k + 1] - b.arc_mm[k]
        t = (s - b.arc_mm[k]) / seg
        d = b.points_mm[k + 1] - b.points_mm[k]
        points = b.points_mm[k] + t[..., None] * d
        tangents = d / seg[..., None]
        radii = b.radii_mm[k] + t * (b.radii_mm[k + 1] - b.radii_mm[k])
        return points, tangents, radii

    def nearest(
        self, points_mm: np.ndarray, chunk: int = 1 << 18
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(branch_id (N,), s_mm (N,), distance_mm (N,)) of the nearest centreline point, over all branches.

        Exact (point to segment), vectorised over points and segments in
        chunks of about ``chunk`` point-segment pairs. Ties (a child's start
        on its parent's centreline) go to the branch listed first.
        """
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        n, m = len(p), len(self._seg_a)
        branch = np.empty(n, np.int64)
        s = np.empty(n)
        dist = np.empty(n)
        step = max(1, chunk // m)
        a, d = self._seg_a, self._seg_d
        len2 = self._seg_len**2
        ad, aa = np.einsum("mk,mk->m", a, d), np.einsum("mk,mk->m", a, a)
        for lo in range(0, n, step):
            q = p[lo : lo + step]
            # |q - a - t d|^2 expanded into matrix products: (n, m) arrays, no (n, m, 3) temporaries.
            rel_d = q @ d.T - ad
            t = np.clip(rel_d / len2, 0.0, 1.0)
            rel2 = np.einsum("nk,nk->n", q, q)[:, None] - 2 * (q @ a.T) + aa
            d2 = rel2 - 2 * t * rel_d + t * t * len2
            j = np.argmin(d2, axis=1)
            tj = t[np.arange(len(q)), j]
            branch[lo : lo + step] = self._seg_branch[j]
            s[lo : lo + step] = self._seg_s0[j] + tj * self._seg_len[j]
            # The distance itself directly, without the expansion's rounding (about 1e-6 mm at 100 mm).
            dist[lo : lo + step] = np.linalg.norm(q - a[j] - tj[:, None] * d[j], axis=1)
        return branch, s, dist

    # --- building -----------------------------------------------------------------------------

    @classmethod
    def from_tree(
        cls,
        tree: Any,
        surface: tuple[np.ndarray, np.ndarray] | None = None,
        source: str | None = None,
        frame: str = "sim",
    ) -> AirwayMap:
        """The simulator's own tree (``sim.tree.AirwayTree``, duck-typed on its Branch fields).

        Ids are the tree's branch ids; each branch's centreline is its
        start-end segment, radii ``radius_start_mm``/``radius_end_mm``; labels
        come from the tree's ``lobe`` field (the branch where a lobe name first
        appears carries it, the branches below it path codes such as ``RLL.1.2``,
        the wider child first). A tree without lobes (``"unknown"``) is
        labelled from its geometry in ``frame``. The frame is the simulator's,
        which is also its world frame: the airway is static, and breathing moves
        the truth, not the map.
        """
        rows = [
            {
                "id": b.id,
                "parent": b.parent,
                "points": np.stack([np.asarray(b.start, float), np.asarray(b.end, float)]),
                "radii": np.array([b.radius_start_mm, b.radius_end_mm], float),
                "lobe_hint": getattr(b, "lobe", UNKNOWN_LOBE),
            }
            for b in tree.branches
        ]
        seed = getattr(tree, "seed", None)
        src = source or (f"sim:{seed}" if seed is not None else "sim")
        hints = [r["lobe_hint"] for r in rows]
        if all(h in NAMED for h in hints):
            labels, lobes = _labels_from_lobes(rows)
            return _build(rows, src, frame, surface, labels=labels, lobes=lobes, renumber=False)
        return _build(rows, src, frame, surface, renumber=False)

    @classmethod
    def from_rows(
        cls,
        rows: list[dict],
        frame: str = "sim",
        source: str = "<rows>",
        surface: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> AirwayMap:
        """A map from branch rows as airway.json has them (``id``, ``parent``, ``points``, ``radii``
        or ``radius``, optional ``label`` and ``lobe``); ids are renumbered densely in their order."""
        return cls.from_json({"schema": SCHEMA, "frame": frame, "branches": rows}, source, surface)

    def to_json(self) -> dict:
        """The airway.json document, without its surface (which :meth:`save` writes beside it)."""
        return {
            "schema": SCHEMA,
            "units": "mm",
            "frame": self.frame,
            "branches": [
                {
                    "id": b.id,
                    "parent": b.parent,
                    "label": b.label,
                    "lobe": b.lobe,
                    "generation": b.generation,
                    "points": b.points_mm.tolist(),
                    "radii": b.radii_mm.tolist(),
                }
                for b in self.branches
            ],
        }

    @classmethod
    def from_json(
        cls, d: Any, source: str = "<json>", surface: tuple[np.ndarray, np.ndarray] | None = None
    ) -> AirwayMap:
        """An airway.json document (its ``surface`` entry is resolved by :meth:`load`, not here)."""
        if not isinstance(d, dict):
            raise MapError(f"airway map {source}: expected a JSON object, got {type(d).__name__}")
        if d.get("schema") != SCHEMA:
            raise MapError(f"airway map {source}: schema {d.get('schema')!r}, expected {SCHEMA!r}")
        if d.get("units", "mm") != "mm":
            raise MapError(f"airway map {source}: units {d.get('units')!r}, expected 'mm'")
        frame = d.get("frame")
        if not isinstance(frame, str) or not frame:
            raise MapError(f"airway map {source}: 'frame' must name the coordinates' frame")
        rows = _rows(d.get("branches"), source)
        have = [("label" in r) for r in rows]
        labels = lobes = None
        if all(have):
            labels = [str(r["label"]) for r in rows]
            lobes = [str(r["lobe"]) for r in rows] if all("lobe" in r for r in rows) else None
        elif any(have):
            missing = next(r["id"] for r in rows if "label" not in r)
            raise MapError(f"airway map {source}: branch {missing} has no label (give all or none)")
        return _build(rows, source, frame, surface, labels=labels, lobes=lobes, renumber=True)

    # --- files --------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """``airway.json``, and its surface beside it as ``<stem>.surface.npz`` when there is one.

        The surface's vertices are stored as float32 (well under a micrometre
        at airway scale), its faces as int32.
        """
        path = Path(path)
        doc = self.to_json()
        try:
            if self.surface is not None:
                surface_path = path.with_name(path.stem + SURFACE_SUFFIX)
                vertices, faces = self.surface
                with open(surface_path, "wb") as f:
                    np.savez_compressed(f, vertices_mm=vertices.astype(np.float32), faces=faces)
                doc["surface"] = {"file": surface_path.name}
            path.write_text(json.dumps(doc))
        except OSError as exc:
            raise MapError(f"airway map {path}: cannot write: {exc}") from None

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
        surface: str | Path | tuple[np.ndarray, np.ndarray] | None = None,
        frame: str | None = None,
        merge_tol_mm: float = 1.0,
    ) -> AirwayMap:
        """An airway map from a file, chosen by its suffix.

        - ``.json``: our own ``airway.json`` (it has a ``schema``), or the
          centreline JSON that ``sim --centreline`` reads
          (``{"branches": [{"id", "parent", "points", "radius" or "radii"}]}``);
        - ``.obj`` / ``.vtk``: centreline polylines (OBJ ``l`` elements, legacy
          VTK ``LINES``), one path from the trachea to each leaf, in any order
          and direction; several files may be given as a list.

        ``surface`` is a mesh file (``.npz`` as :meth:`save` writes, ``.vtk``,
        ``.stl``, ``.obj``, ``.ply``, ``.off``) or ``(vertices, faces)``: it is
        kept as the map's surface and gives the radii where the centreline has
        none of its own. ``frame`` names the coordinates' frame, over what the
        file says (a JSON ``frame``, a 3D Slicer ``SPACE=`` header); with
        neither, external files are taken as ``"LPS"`` (3D Slicer writes models
        in LPS since 4.11). ``merge_tol_mm``: how close two paths' points must
        be to count as one branch (polylines only).
        """
        if isinstance(path, (str, os.PathLike)):
            paths = [Path(path)]
        else:
            paths = [Path(p) for p in path]
            if not paths:
                raise MapError("airway map: no files given")
        for p in paths:
            if not p.is_file():
                raise MapError(f"airway map file not found: {p}")
        suffixes = {p.suffix.lower() for p in paths}
        source = "+".join(str(p) for p in paths)
        if suffixes == {".json"} and len(paths) == 1:
            return _load_json(paths[0], surface, frame)
        if suffixes <= {".obj", ".vtk"}:
            return _load_polylines(paths, surface, frame, source, merge_tol_mm)
        raise MapError(
            f"airway map {source}: unsupported format {sorted(suffixes)}; "
            "use airway.json, a centreline .json, or centreline polylines (.obj, .vtk)"
        )


# --- validation and assembly ----------------------------------------------------------------------


def _check_geometry(points: np.ndarray, radii: np.ndarray, where: str, branch_id: Any) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise MapError(
            f"airway map {where}: branch {branch_id}: points must be at least 2 [x, y, z], "
            f"got shape {points.shape}"
        )
    if not np.isfinite(points).all():
        raise MapError(f"airway map {where}: branch {branch_id}: non-finite coordinates")
    if radii.shape != (len(points),):
        raise MapError(
            f"airway map {where}: branch {branch_id}: {radii.shape[0] if radii.ndim else 1} radii "
            f"for {len(points)} points"
        )
    if not (np.isfinite(radii).all() and (radii > 0).all()):
        raise MapError(f"airway map {where}: branch {branch_id}: radii must be finite and > 0")
    if (np.linalg.norm(np.diff(points, axis=0), axis=1) <= 0).any():
        raise MapError(f"airway map {where}: branch {branch_id}: repeated consecutive points")


def _checked_surface(surface: tuple[np.ndarray, np.ndarray], where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        vertices, faces = surface
        vertices = np.array(vertices, dtype=np.float64)  # copies: the caller's arrays stay writable
        faces = np.array(faces, dtype=np.int32)
    except (TypeError, ValueError) as exc:
        raise MapError(f"airway map {where}: surface must be (vertices, faces): {exc}") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MapError(
            f"airway map {where}: surface shapes {vertices.shape}, {faces.shape}; expected (V,3), (F,3)"
        )
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise MapError(f"airway map {where}: surface faces index outside its {len(vertices)} vertices")
    if not np.isfinite(vertices).all():
        raise MapError(f"airway map {where}: surface has non-finite vertices")
    vertices.setflags(write=False)
    faces.setflags(write=False)
    return vertices, faces


def _depths(parents: list[int | None], where: str) -> list[int]:
    """Generation of each node; raises on a cycle (a node that never reaches the root)."""
    n = len(parents)
    depth: list[int | None] = [None] * n
    for i in range(n):
        chain: list[int] = []
        j: int | None = i
        while j is not None and depth[j] is None:
            chain.append(j)
            if len(chain) > n:
                raise MapError(f"airway map {where}: the parents of branch {i} form a cycle")
            j = parents[j]
        base = -1 if j is None else depth[j]
        assert base is not None  # the walk stopped at the root or at a node whose depth is known
        for k in reversed(chain):
            base += 1
            depth[k] = base
    return depth  # type: ignore[return-value]


def _rows(branches: Any, where: str) -> list[dict]:
    """Branch rows from JSON: id, parent, points (N,3), radii (N,) or None, and the optional fields."""
    if not isinstance(branches, list) or not branches:
        raise MapError(f"airway map {where}: 'branches' must be a non-empty list")
    rows, seen = [], set()
    for k, row in enumerate(branches):
        if not isinstance(row, dict):
            raise MapError(f"airway map {where}: branches[{k}] is not an object")
        try:
            bid = row["id"]
            parent = row.get("parent")
            if not isinstance(bid, int) or isinstance(bid, bool):
                raise TypeError(f"id {bid!r} is not an integer")
            if parent is not None and (not isinstance(parent, int) or isinstance(parent, bool)):
                raise TypeError(f"parent {parent!r} is not an integer or null")
            points = np.asarray(row["points"], dtype=np.float64)
            if "radii" in row:
                radii = np.asarray(row["radii"], dtype=np.float64)
            elif "radius" in row:
                radii = np.full(len(points), float(row["radius"]))
            else:
                radii = None
        except KeyError as exc:
            raise MapError(f"airway map {where}: branches[{k}]: missing {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise MapError(f"airway map {where}: branches[{k}]: {exc}") from None
        if bid in seen:
            raise MapError(f"airway map {where}: duplicate branch id {bid}")
        seen.add(bid)
        out = {"id": bid, "parent": parent, "points": points, "radii": radii, "per_point": "radii" in row}
        for key in ("label", "lobe"):
            if key in row:
                out[key] = row[key]
        rows.append(out)
    return rows


def _polyline_distance(point: np.ndarray, polyline: np.ndarray) -> float:
    a, d = polyline[:-1], np.diff(polyline, axis=0)
    len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    t = np.clip(np.einsum("ij,ij->i", point - a, d) / len2, 0, 1)
    return float(np.min(np.linalg.norm(point - (a + t[:, None] * d), axis=1)))


def _build(
    rows: list[dict],
    source: str,
    frame: str,
    surface: tuple[np.ndarray, np.ndarray] | None,
    labels: list[str] | None = None,
    lobes: list[str] | None = None,
    renumber: bool = True,
) -> AirwayMap:
    """Check rows (id, parent, points, radii) and make them a map: dense ids, children, generations,
    labels."""
    ids = [r["id"] for r in rows]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise MapError(f"airway map {source}: duplicate branch ids {dup}")
    order = sorted(range(len(rows)), key=lambda k: ids[k]) if renumber else list(range(len(rows)))
    new_id = {ids[k]: i for i, k in enumerate(order)}
    if not renumber and ids != list(range(len(rows))):
        raise MapError(f"airway map {source}: branch ids must be 0..{len(rows) - 1} in order")
    rows = [rows[k] for k in order]
    labels = [labels[k] for k in order] if labels is not None else None
    lobes = [lobes[k] for k in order] if lobes is not None else None
    parents: list[int | None] = []
    for r in rows:
        if r["parent"] is not None and r["parent"] not in new_id:
            raise MapError(f"airway map {source}: branch {r['id']}: parent {r['parent']} does not exist")
        parents.append(None if r["parent"] is None else new_id[r["parent"]])
    roots = [r["id"] for r, p in zip(rows, parents, strict=True) if p is None]
    if len(roots) != 1:
        raise MapError(
            f"airway map {source}: expected one root (a branch with parent null), found {len(roots)}"
            + (f": {roots}" if roots else "")
        )
    generation = _depths(parents, source)
    for r in rows:
        radii = r["radii"] if r["radii"] is not None else np.ones(len(r["points"]))
        _check_geometry(r["points"], radii, source, r["id"])
    missing = [r["id"] for r in rows if r["radii"] is None]
    if missing:
        raise MapError(f"airway map {source}: branches {missing} have no radii")
    for r, p in zip(rows, parents, strict=True):
        if p is None:
            continue
        parent = rows[p]
        gap = _polyline_distance(r["points"][0], parent["points"])
        parent_r = float(np.max(parent["radii"]))
        if gap > parent_r * CHILD_GAP_RADII + CHILD_GAP_MM:
            raise MapError(
                f"airway map {source}: branch {r['id']} starts {gap:.1f} mm from its parent "
                f"{parent['id']}'s centreline (inconsistent map)"
            )
    children: list[list[int]] = [[] for _ in rows]
    for i, p in enumerate(parents):
        if p is not None:
            children[p].append(i)
    if labels is None:
        labels, lobes = anatomical_labels(
            parents, [r["points"] for r in rows], [r["radii"] for r in rows], frame, source
        )
    elif lobes is None:
        lobes = _lobes_of(parents, labels)
    branches = [
        MapBranch(
            i,
            parents[i],
            tuple(children[i]),
            r["points"],
            r["radii"],
            labels[i],
            lobes[i],
            generation[i],
        )
        for i, r in enumerate(rows)
    ]
    return AirwayMap(branches, surface, frame, source)


# --- labels -----------------------------------------------------------------------------------


def _code_order(children: list[int], radii: list[np.ndarray]) -> list[int]:
    """Children in path-code order: the wider (major) child first, then by id."""
    return sorted(children, key=lambda c: (-float(np.median(radii[c])), c))


def _path_codes(parents: list[int | None], radii: list[np.ndarray], labels: list[str | None]) -> list[str]:
    """Fill unnamed branches with a code under their parent's label: ``RLL.1``, ``RLL.1.2``."""
    children: list[list[int]] = [[] for _ in parents]
    for i, p in enumerate(parents):
        if p is not None:
            children[p].append(i)
    out = list(labels)
    root = parents.index(None)
    stack = [root]
    while stack:
        b = stack.pop()
        unnamed = [c for c in _code_order(children[b], radii) if out[c] is None]
        for k, c in enumerate(unnamed, start=1):
            out[c] = f"B{k}" if b == root else f"{out[b]}.{k}"
        stack.extend(children[b])
    return out  # type: ignore[return-value]


def _lobes_of(parents: list[int | None], labels: list[str]) -> list[str]:
    """A named branch is its own lobe; below a lobe, that lobe; anything else ``unknown``."""
    out = []
    for i, label in enumerate(labels):
        if label in NAMED:
            out.append(label)
            continue
        j = parents[i]
        while j is not None and labels[j] not in LOBES:
            j = parents[j]
        out.append(labels[j] if j is not None else UNKNOWN_LOBE)
    return out


def _labels_from_lobes(rows: list[dict]) -> tuple[list[str], list[str]]:
    """Labels for the simulator's tree, whose branches carry their lobe: where a lobe name first
    appears it is the label; below, path codes."""
    parents = [r["parent"] for r in rows]
    hints = [r["lobe_hint"] for r in rows]
    named: list[str | None] = [
        h if (p is None or hints[p] != h) and h in NAMED else None
        for h, p in zip(hints, parents, strict=True)
    ]
    if len({x for x in named if x}) != sum(1 for x in named if x):
        named = [None if p is not None else "trachea" for p in parents]  # a repeated name: codes only
    labels = _path_codes(parents, [r["radii"] for r in rows], named)
    return labels, _lobes_of(parents, labels)


def frame_axes(frame: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(patient right, superior) as unit vectors in ``frame``, or None when the frame does not say.

    ``"sim"``: the trachea runs down +x from the origin (superior is -x) and the
    right main bronchus leaves toward +y. A three-letter code names where each
    axis points: ``"LPS"`` has +x to the patient's left, +y posterior, +z
    superior; ``"RAS"`` has +x right, +y anterior, +z superior.
    """
    if frame == "sim":
        return np.array([0.0, 1.0, 0.0]), np.array([-1.0, 0.0, 0.0])
    code = frame.upper()
    groups = {"L": "LR", "R": "LR", "A": "AP", "P": "AP", "S": "IS", "I": "IS"}
    if len(code) != 3 or sorted(groups.get(c, "?") for c in code) != ["AP", "IS", "LR"]:
        return None
    right, superior = np.zeros(3), np.zeros(3)
    for axis, c in enumerate(code):
        if c in "LR":
            right[axis] = 1.0 if c == "R" else -1.0
        elif c in "SI":
            superior[axis] = 1.0 if c == "S" else -1.0
    return right, superior


def _direction(points: np.ndarray) -> np.ndarray:
    d = points[-1] - points[0]
    return d / max(float(np.linalg.norm(d)), 1e-12)


def anatomical_labels(
    parents: list[int | None],
    points: list[np.ndarray],
    radii: list[np.ndarray],
    frame: str,
    source: str = "",
) -> tuple[list[str], list[str]]:
    """(labels, lobes) from the tree's shape, for a map in a patient frame.

    The rule, each step using a branch's start-to-end direction:

    - the root is the trachea; of its two children the one further to the
      patient's right is RMB, the other LMB;
    - RMB's two children: the more superior is RUL, the other BI (three
      children, a trifurcation: the most superior RUL, then the more inferior
      of the other two RLL, the last RML);
    - BI's two children: the more inferior is RLL, the other RML;
    - LMB's two children: the more superior is LUL, the other LLL;
    - everything below a lobar bronchus gets a path code under it
      (``RLL.1``, ``RLL.1.2``: the wider child first, then by id).

    Where the frame gives no right/superior (an unknown frame name) or a
    branch does not have the expected children, the branches below it get
    path codes instead (``B1``, ``B1.2`` under the trachea) and a warning is
    logged; their lobe is ``unknown``.
    """
    n = len(parents)
    children: list[list[int]] = [[] for _ in range(n)]
    for i, p in enumerate(parents):
        if p is not None:
            children[p].append(i)
    root = parents.index(None)
    named: list[str | None] = [None] * n
    named[root] = "trachea"
    axes = frame_axes(frame)
    where = source or "<map>"
    if axes is None:
        if n > 1:
            log.warning("airway map %s: frame %r gives no patient directions; path codes only", where, frame)
    else:
        right, sup = axes
        d = [_direction(p) for p in points]

        def by(ids: list[int], axis: np.ndarray) -> list[int]:
            return sorted(ids, key=lambda i: -float(d[i] @ axis))  # most along ``axis`` first

        def name(parent: int, wanted: int, names: tuple[str, ...], ordered: list[int]) -> bool:
            kids = children[parent]
            if len(kids) != wanted:
                log.warning(
                    "airway map %s: %s has %d children, expected %d; path codes below it",
                    where,
                    named[parent],
                    len(kids),
                    wanted,
                )
                return False
            for i, label in zip(ordered, names, strict=True):
                named[i] = label
            return True

        kids = children[root]
        if name(root, 2, ("RMB", "LMB"), by(kids, right)):
            rmb, lmb = named.index("RMB"), named.index("LMB")
            if len(children[rmb]) == 3:
                rul, *rest = by(children[rmb], sup)
                name(rmb, 3, ("RUL", "RML", "RLL"), [rul, *by(rest, sup)])
            elif name(rmb, 2, ("RUL", "BI"), by(children[rmb], sup)):
                bi = named.index("BI")
                name(bi, 2, ("RML", "RLL"), by(children[bi], sup))
            name(lmb, 2, ("LUL", "LLL"), by(children[lmb], sup))
    labels = _path_codes(parents, radii, named)
    return labels, _lobes_of(parents, labels)


# --- loaders ----------------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise MapError(f"airway map {path}: not JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"airway map {path}: cannot read: {exc}") from None


def _load_json(
    path: Path, surface: str | Path | tuple[np.ndarray, np.ndarray] | None, frame: str | None
) -> AirwayMap:
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise MapError(f"airway map {path}: expected a JSON object, got {type(doc).__name__}")
    file_frame = doc.get("frame") if isinstance(doc.get("frame"), str) else None
    frame_here = frame or file_frame or "LPS"
    surface_arrays = load_surface_arrays(surface, str(path), frame_here) if surface is not None else None
    if "schema" in doc:
        if surface_arrays is None and isinstance(doc.get("surface"), dict):
            name = doc["surface"].get("file")
            if not isinstance(name, str):
                raise MapError(f"airway map {path}: surface.file must be a file name")
            surface_arrays = load_surface_arrays(path.parent / name, str(path))
        if frame is not None and frame != doc.get("frame"):
            log.warning("airway map %s: says frame %r; using %r as asked", path, doc.get("frame"), frame)
            doc = {**doc, "frame": frame}
        return AirwayMap.from_json(doc, str(path), surface_arrays)
    if "branches" not in doc:
        raise MapError(
            f"airway map {path}: neither an airway.json (no 'schema') nor a centreline JSON (no 'branches')"
        )
    return _centreline_json(doc, path, surface_arrays, frame_here)


def _centreline_json(
    doc: dict, path: Path, surface: tuple[np.ndarray, np.ndarray] | None, frame: str | None
) -> AirwayMap:
    """The centreline JSON of ``sim --centreline``: one row per polyline. A row that is its parent's
    only child continues it and is joined to it, so that a branch runs from bifurcation to bifurcation."""
    source = str(path)
    frame = frame or doc.get("frame") or "LPS"
    rows = _rows(doc["branches"], source)
    by_id = {r["id"]: r for r in rows}
    for r in rows:
        if r["parent"] is not None and r["parent"] not in by_id:
            raise MapError(f"airway map {source}: branch {r['id']}: parent {r['parent']} does not exist")
    index = {r["id"]: k for k, r in enumerate(rows)}
    _depths([None if r["parent"] is None else index[r["parent"]] for r in rows], source)
    probe = SurfaceProbe(surface) if surface is not None else None
    for r in rows:
        r["points"], r["radii"] = _dedupe(r["points"], r["radii"], source, r["id"])
        if probe is not None and not r["per_point"] and len(r["points"]) >= 2:
            # Measured beats a per-branch radius; measured every millimetre, the polyline kept.
            r["points"], _ = _densify(r["points"], None, 1.0)
            r["radii"] = probe.radii(r["points"])
    kids: dict[int, list[int]] = {r["id"]: [] for r in rows}
    for r in sorted(rows, key=lambda r: r["id"]):
        if r["parent"] is not None:
            kids[r["parent"]].append(r["id"])
    owner: dict[int, int] = {}
    merged = []
    for head in sorted(rows, key=lambda r: r["id"]):
        if head["parent"] is not None and len(kids[head["parent"]]) == 1:
            continue  # a continuation: part of its parent's chain
        chain = dict(head)
        owner[head["id"]] = head["id"]
        tail = head["id"]
        while len(kids[tail]) == 1:
            tail = kids[tail][0]
            chain["points"], chain["radii"] = _join(chain, by_id[tail])
            owner[tail] = head["id"]
        merged.append(chain)
    for r in merged:
        if r["parent"] is not None:
            r["parent"] = owner[r["parent"]]
    _fill_default_radii(merged, source)
    return _build(merged, source, frame, surface, renumber=True)


def _join(a: dict, b: dict) -> tuple[np.ndarray, np.ndarray | None]:
    pts_b, rad_b = b["points"], b["radii"]
    if np.linalg.norm(pts_b[0] - a["points"][-1]) < 1e-9:
        pts_b = pts_b[1:]
        rad_b = rad_b[1:] if rad_b is not None else None
    pts = np.concatenate([a["points"], pts_b])
    if a["radii"] is None or rad_b is None:
        return pts, None
    return pts, np.concatenate([a["radii"], rad_b])


def _dedupe(
    points: np.ndarray, radii: np.ndarray | None, where: str, branch_id: Any
) -> tuple[np.ndarray, np.ndarray | None]:
    """Drop consecutive repeated points (exports often repeat a junction point)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise MapError(f"airway map {where}: branch {branch_id}: points must be [x, y, z] rows")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    if radii is not None and radii.shape == (len(points),):
        radii = radii[keep]
    return points[keep], radii


# A typical adult airway when no radius is known: trachea 9 mm, Weibel's 2^(-1/3) per generation.
DEFAULT_TRACHEA_RADIUS_MM = 9.0
DEFAULT_RADIUS_RATIO = 0.79
MIN_DEFAULT_RADIUS_MM = 1.0


def default_radius_mm(generation: int) -> float:
    return max(MIN_DEFAULT_RADIUS_MM, DEFAULT_TRACHEA_RADIUS_MM * DEFAULT_RADIUS_RATIO**generation)


def _fill_default_radii(rows: list[dict], source: str) -> None:
    """Radii by generation (:func:`default_radius_mm`) for the rows that have none, with one warning."""
    by_id = {r["id"]: r for r in rows}
    missing = [r for r in rows if r["radii"] is None]
    for row in missing:
        generation, up = 0, row["parent"]
        while up is not None:
            generation, up = generation + 1, by_id[up]["parent"]
        row["radii"] = np.full(len(row["points"]), default_radius_mm(generation))
    if missing:
        log.warning(
            "airway map %s: %d of %d branches have no radius and no surface was given; using %.0f mm "
            "at the trachea, times %.2f per generation",
            source,
            len(missing),
            len(rows),
            DEFAULT_TRACHEA_RADIUS_MM,
            DEFAULT_RADIUS_RATIO,
        )


def load_surface_arrays(
    surface: str | Path | tuple[np.ndarray, np.ndarray], where: str = "", frame: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V,3) float64 mm, faces (F,3) int32) from a mesh file or a (vertices, faces) pair.

    ``.npz`` (as :meth:`AirwayMap.save` writes) and legacy ``.vtk`` POLYDATA
    need numpy only; STL, OBJ, PLY and OFF go through trimesh, other VTK
    datasets through meshio.
    """
    if not isinstance(surface, (str, Path)):
        return _checked_surface(surface, where)
    path = Path(surface)
    if not path.is_file():
        raise MapError((f"airway map {where}: " if where else "") + f"surface file not found: {path}")
    space = file_space(path)
    if frame is not None and space is not None and space != frame.upper():
        raise MapError(
            (f"airway map {where}: " if where else "")
            + f"the surface {path} says SPACE={space} but the centreline is in {frame}"
        )
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path) as data:
                vertices, faces = data["vertices_mm"], data["faces"]
        elif suffix == ".vtk":
            from shared import vtk_legacy

            if vtk_legacy.is_polydata(path):
                poly = vtk_legacy.read(path)
                vertices, faces = poly.points, poly.triangles
            else:
                import meshio

                m = meshio.read(path)
                tris = [c.data for c in m.cells if c.type == "triangle"]
                vertices, faces = m.points, (np.concatenate(tris) if tris else np.zeros((0, 3), int))
        elif suffix in (".stl", ".obj", ".ply", ".off"):
            import trimesh

            # force="mesh" always returns a Trimesh; the stubs say Geometry, which has no vertices/faces.
            mesh: trimesh.Trimesh = trimesh.load(path, force="mesh", process=True)  # type: ignore[assignment]
            vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        else:
            raise MapError(f"airway surface {path}: unsupported format {suffix}")
    except MapError:
        raise
    except ConfigError as exc:  # the VTK reader's own errors name the file already
        raise MapError(str(exc)) from None
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise MapError(f"airway surface {path}: cannot read: {exc}") from None
    if len(faces) == 0:
        raise MapError(f"airway surface {path}: no triangles")
    return _checked_surface((vertices, faces), str(path))


WALL_COS = 0.7071  # a wall point's normal is within 45 degrees of perpendicular to the centreline


class SurfaceProbe:
    """Measures lumen radii on a surface (its KD-tree and vertex normals, built once).

    Around a centreline point, the lumen's ring is the set of wall vertices in
    a slab across the local tangent (half-thickness ``slab_mm``): "wall" as
    their normal is within 45 degrees of perpendicular to the tangent, which
    leaves out end caps (a leaf's closed tip, the trachea's cut), and within 1.5
    times the nearest wall vertex's distance, which leaves out other branches.
    The radius is the median of their distances to the centreline; a point
    with no ring takes the nearest wall vertex's distance.
    """

    def __init__(
        self, surface: tuple[np.ndarray, np.ndarray], slab_mm: float = 1.0, spacing_mm: float = 0.5
    ) -> None:
        from scipy.spatial import cKDTree

        vertices, faces = np.asarray(surface[0], np.float64), np.asarray(surface[1])
        self.slab_mm = slab_mm
        tri = vertices[faces]
        face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted
        normals = np.zeros_like(vertices)
        for k in range(3):
            np.add.at(normals, faces[:, k], face_n)
        # Faces larger than spacing^2 (a coarse mesh: long thin tube walls) get points inside them too,
        # so that every slab across the lumen finds its ring.
        area = 0.5 * np.linalg.norm(face_n, axis=1)
        n_extra = np.ceil(area / spacing_mm**2).astype(np.int64) - 1
        big = np.flatnonzero(n_extra > 0)
        extra_p, extra_n = np.zeros((0, 3)), np.zeros((0, 3))
        if len(big):
            owner = np.repeat(big, n_extra[big])
            uv = np.random.default_rng(0).random((len(owner), 2))
            flip = uv.sum(axis=1) > 1
            uv[flip] = 1 - uv[flip]
            t = tri[owner]
            extra_p = t[:, 0] + uv[:, :1] * (t[:, 1] - t[:, 0]) + uv[:, 1:] * (t[:, 2] - t[:, 0])
            extra_n = face_n[owner]
        self.points = np.concatenate([vertices, extra_p])
        normals = np.concatenate([normals, extra_n])
        self.normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        self.tree = cKDTree(self.points)

    def radii(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64)
        tangent = np.gradient(points, axis=0) if len(points) > 1 else np.array([[1.0, 0, 0]])
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        nearest = np.full(len(points), np.nan)  # the nearest wall point's distance
        todo = np.arange(len(points))
        for k in (32, 256, 2048):
            k = min(k, len(self.points))
            dist, idx = self.tree.query(points[todo], k=k)
            dist, idx = dist.reshape(len(todo), k), idx.reshape(len(todo), k)
            wall = np.abs(np.einsum("pkc,pc->pk", self.normals[idx], tangent[todo])) < WALL_COS
            found = wall.any(axis=1)
            nearest[todo[found]] = dist[found, np.argmax(wall[found], axis=1)]
            todo = todo[~found]
            if not len(todo) or k == len(self.points):
                break
        out = np.full(len(points), np.nan)
        for i in np.flatnonzero(np.isfinite(nearest)):
            p, t, r0 = points[i], tangent[i], nearest[i]
            ids = self.tree.query_ball_point(p, 1.5 * r0 + self.slab_mm)
            rel = self.points[ids] - p
            along = rel @ t
            radial = np.linalg.norm(rel - along[:, None] * t, axis=1)
            ring = (np.abs(along) <= self.slab_mm) & (radial <= 1.5 * r0)
            ring &= np.abs(self.normals[ids] @ t) < WALL_COS
            out[i] = float(np.median(radial[ring])) if ring.any() else r0
        ok = np.isfinite(out)
        if not ok.any():
            raise MapError("the surface has no wall around this centreline (is it the right surface?)")
        if not ok.all():  # no wall found near these points: interpolate along the centreline
            out = np.interp(np.arange(len(out)), np.flatnonzero(ok), out[ok])
        return np.maximum(out, 1e-3)


def radii_from_surface(points: np.ndarray, surface: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The lumen radius at each centreline point, measured on the surface (see :class:`SurfaceProbe`)."""
    return SurfaceProbe(surface).radii(points)


# --- centreline polylines -------------------------------------------------------------------------

_SPACE = re.compile(rb"SPACE=([A-Za-z]{3})\b")


def file_space(path: Path) -> str | None:
    """The coordinate system a model file names in its header, as 3D Slicer writes it ("3D Slicer
    output. SPACE=LPS" in a VTK title, an STL header, an OBJ comment), or None."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if path.suffix.lower() == ".npz":
        return None
    found = _SPACE.search(head)
    return found.group(1).decode().upper() if found else None


def _polyline_frame(paths: list[Path], frame: str | None, source: str) -> str:
    """The frame asked for, else the one the files name (they must agree), else LPS."""
    named = {p: file_space(p) for p in paths}
    spaces = {v for v in named.values() if v}
    if len(spaces) > 1:
        raise MapError(f"airway map {source}: the files name different frames: {sorted(spaces)}")
    in_file = spaces.pop() if spaces else None
    if frame is None:
        return in_file or "LPS"
    if in_file is not None and in_file != frame.upper():
        log.warning("airway map %s: the file says SPACE=%s; using frame %s as asked", source, in_file, frame)
    return frame


# How far a path's root end may lie from the common one.
ROOT_GAP_MM = 5.0
# Names of a per-point radius array in VTK centrelines (VMTK, 3D Slicer's Extract Centerline).
RADIUS_ARRAYS = ("Radius", "MaximumInscribedSphereRadius", "radius")


def read_obj_polylines(path: Path) -> list[np.ndarray]:
    """The ``l`` polylines of an OBJ file, as (N, 3) arrays; ``o``/``g`` start a new object.

    An object written as two-point segments (``l i j`` per segment) is chained
    back into polylines through the vertices its segments share.
    """
    vertices: list[list[float]] = []
    objects: list[list[list[int]]] = [[]]
    faces = 0
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise MapError(f"airway map {path}: cannot read: {exc}") from None
    for number, raw in enumerate(text.splitlines(), start=1):
        words = raw.split("#", 1)[0].split()
        if not words:
            continue
        key = words[0]
        try:
            if key == "v":
                vertices.append([float(w) for w in words[1:4]])
                if len(vertices[-1]) != 3:
                    raise ValueError("a vertex needs x y z")
            elif key == "l":
                idx = [int(w.split("/")[0]) for w in words[1:]]
                idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
                if any(not 0 <= i < len(vertices) for i in idx):
                    raise ValueError(f"a line refers to a vertex outside 1..{len(vertices)}")
                objects[-1].append(idx)
            elif key in ("o", "g"):
                objects.append([])
            elif key == "f":
                faces += 1
        except ValueError as exc:
            raise MapError(f"airway map {path}: line {number}: {exc}") from None
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    polylines = []
    for elements in objects:
        if elements and all(len(e) == 2 for e in elements):
            elements = _chain(elements)
        polylines += [v[e] for e in elements if len(e) >= 2]
    if not polylines:
        hint = " (it has faces: a surface? pass it as surface=)" if faces else ""
        raise MapError(f"airway map {path}: no polylines ('l' elements){hint}")
    return polylines


def _chain(segments: list[list[int]]) -> list[list[int]]:
    """Two-point segments joined into maximal chains through vertices that exactly two segments share."""
    adjacent: dict[int, list[int]] = {}
    for a, b in segments:
        adjacent.setdefault(a, []).append(b)
        adjacent.setdefault(b, []).append(a)
    used: set[tuple[int, int]] = set()
    chains = []
    starts = [v for v, n in adjacent.items() if len(n) != 2] or [next(iter(adjacent))]
    for start in starts:
        for nxt in adjacent[start]:
            if (start, nxt) in used:
                continue
            chain, prev, cur = [start], start, nxt
            used.update({(prev, cur), (cur, prev)})
            chain.append(cur)
            while len(adjacent[cur]) == 2:
                a, b = adjacent[cur]
                step = b if a == prev else a
                if (cur, step) in used:
                    break
                used.update({(cur, step), (step, cur)})
                prev, cur = cur, step
                chain.append(cur)
            chains.append(chain)
    return chains


def read_vtk_polylines(path: Path) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
    """The ``LINES`` of a legacy VTK POLYDATA file, with per-point radii when it has a radius array."""
    from shared import vtk_legacy

    try:
        poly = vtk_legacy.read(path)
    except vtk_legacy.VtkError as exc:
        raise MapError(str(exc)) from None
    if not poly.lines:
        raise MapError(f"airway map {path}: no LINES (a centreline is polylines; a surface goes in surface=)")
    radius = next((poly.point_data[k] for k in RADIUS_ARRAYS if k in poly.point_data), None)
    lines = [poly.points[c] for c in poly.lines]
    if radius is None or np.ndim(radius) != 1:
        return lines, None
    return lines, [np.asarray(radius, np.float64)[c] for c in poly.lines]


def _densify(
    points: np.ndarray, radii: np.ndarray | None, step_mm: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Points every ``step_mm`` at most, keeping the originals; repeated points dropped."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    points = points[keep]
    radii = radii[keep] if radii is not None else None
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    n = np.maximum(1, np.ceil(seg / step_mm).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n] + [[0.0]])
    k = np.concatenate([np.full(m, i) for i, m in enumerate(n)] + [[len(points) - 2]])
    t[-1] = 1.0
    out = points[k] + t[:, None] * (points[k + 1] - points[k])
    if radii is None:
        return out, None
    return out, radii[k] + t * (radii[k + 1] - radii[k])


def _distances_to_polyline(points: np.ndarray, polyline: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """Each point's distance to a polyline (point to segment), vectorised."""
    a, d = polyline[:-1], np.diff(polyline, axis=0)
    len2 = np.maximum(np.einsum("mk,mk->m", d, d), 1e-300)
    ad, aa = np.einsum("mk,mk->m", a, d), np.einsum("mk,mk->m", a, a)
    out = np.empty(len(points))
    step = max(1, chunk // len(a))
    for lo in range(0, len(points), step):
        q = points[lo : lo + step]
        rel_d = q @ d.T - ad
        t = np.clip(rel_d / len2, 0.0, 1.0)
        d2 = np.einsum("nk,nk->n", q, q)[:, None] - 2 * (q @ a.T) + aa - 2 * t * rel_d + t * t * len2
        out[lo : lo + step] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


@dataclasses.dataclass
class _Path:
    points: np.ndarray
    radii: np.ndarray | None
    arc: np.ndarray = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        self.arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])


def _orient(paths: list[_Path], superior: np.ndarray | None, where: str) -> list[_Path]:
    """Every path starting at the root: the end all paths share (so leaf-first paths are reversed).

    A single path starts at its wider end when it has radii, else at its more
    superior end when the frame says which way is up, else as written.
    """
    if len(paths) == 1:
        p = paths[0]
        if p.radii is not None:
            k = max(1, len(p.radii) // 10)
            flip = p.radii[-k:].mean() > p.radii[:k].mean()
        elif superior is not None:
            flip = float(p.points[-1] @ superior) > float(p.points[0] @ superior)
        else:
            log.warning(
                "airway map %s: one path and no way to tell its root end; taking it as written", where
            )
            flip = False
        return [_Path(p.points[::-1], None if p.radii is None else p.radii[::-1])] if flip else paths
    ends = np.array([[p.points[0], p.points[-1]] for p in paths])  # (P, 2, 3)

    def spread(e: np.ndarray) -> float:
        return float(np.median(np.min(np.linalg.norm(ends[1:] - e, axis=2), axis=1)))

    root = min((ends[0, 0], ends[0, 1]), key=spread)
    out = []
    for k, (p, e) in enumerate(zip(paths, ends, strict=True)):
        d0, d1 = np.linalg.norm(e - root, axis=1)
        if min(d0, d1) > ROOT_GAP_MM:
            raise MapError(
                f"airway map {where}: path {k} has no end within {ROOT_GAP_MM:.0f} mm of the others' common "
                "end; expected one path from the trachea to each leaf"
            )
        out.append(p if d0 <= d1 else _Path(p.points[::-1], None if p.radii is None else p.radii[::-1]))
    return out


def _departure(a: _Path, b: _Path, start: int, tol_mm: float, persist_mm: float) -> int:
    """The index of a's last point shared with b, from ``start`` on.

    a leaves b where it stays further than ``tol_mm`` from b for
    ``persist_mm`` (or to its end); the split is then moved back to the last
    point within a third of the tolerance, nearer the true bifurcation. a is
    scanned in chunks against the part of b at about the same arc length (paths
    from one root run in step while they are together), and the scan stops at
    the first departure.
    """
    chunk = 128
    dist = np.empty(0)
    i0 = start
    while i0 < len(a.points):
        i1 = min(len(a.points), i0 + chunk)
        lo, hi = a.arc[i0], a.arc[i1 - 1]
        margin = 10.0 + 0.05 * hi
        j0 = max(0, int(np.searchsorted(b.arc, lo - margin)) - 1)
        j1 = min(len(b.points), int(np.searchsorted(b.arc, hi + margin)) + 1)
        part = (
            _distances_to_polyline(a.points[i0:i1], b.points[j0:j1])
            if j1 - j0 >= 2
            else np.full(i1 - i0, np.inf)
        )
        dist = np.concatenate([dist, part])
        far = dist > tol_mm
        arc = a.arc[start : start + len(dist)]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], far.astype(np.int8), [0]])))
        for run_lo, run_hi in zip(edges[::2], edges[1::2], strict=True):
            reaches_end = start + run_hi == len(a.points)
            if reaches_end or arc[run_hi - 1] - arc[run_lo] >= persist_mm:
                near = np.flatnonzero(dist[:run_lo] <= tol_mm / 3)
                return start + (int(near[-1]) if len(near) else 0)
        i0 = i1
    return len(a.points) - 1


def _closest_index(p: _Path, point: np.ndarray, start: int) -> int:
    return start + int(np.argmin(np.linalg.norm(p.points[start:] - point, axis=1)))


def branches_from_paths(
    paths: list[np.ndarray],
    radii: list[np.ndarray] | None = None,
    tol_mm: float = 1.0,
    superior: np.ndarray | None = None,
    where: str = "",
) -> list[dict]:
    """Branch rows (id, parent, points, radii or None) from root-to-leaf centreline paths.

    Paths may come in any order and either direction; each is turned to start
    at the root (:func:`_orient`). Points of two paths within ``tol_mm`` of each
    other are the same branch: recursively, the paths that leave a
    representative path at its first bifurcation (within ``2 * tol_mm`` of
    each other along it) form children, grouped by which of them stay
    together beyond it. Each child starts exactly at its parent's end. A path
    that lies entirely along another adds nothing and is dropped with a
    warning.
    """
    step = min(0.5, tol_mm / 2)
    items = []
    for k, pts in enumerate(paths):
        pts = np.asarray(pts, dtype=np.float64)
        pts_r = None if radii is None else np.asarray(radii[k], dtype=np.float64)
        if len(pts) < 2 or not np.isfinite(pts).all():
            raise MapError(f"airway map {where}: path {k} has {len(pts)} points or non-finite coordinates")
        dense, dense_r = _densify(pts, pts_r, step)
        if len(dense) < 2:
            raise MapError(f"airway map {where}: path {k} has zero length")
        items.append(_Path(dense, dense_r))
    items = _orient(items, superior, where)
    jitter_mm = max(2 * tol_mm, 1.0)
    persist_mm = 2 * tol_mm + 1.0
    rows: list[dict] = []
    # (members, start index on each member, parent row, the point the branch starts at)
    stack: list[tuple[list[int], dict[int, int], int | None, np.ndarray | None]] = [
        (list(range(len(items))), dict.fromkeys(range(len(items)), 0), None, None)
    ]
    while stack:
        members, start, parent, first = stack.pop()
        r = members[0]
        rep = items[r]
        split = len(rep.points) - 1
        departs: dict[int, int] = {}
        for k in members[1:]:
            departs[k] = _departure(rep, items[k], start[r], tol_mm, persist_mm)
        if departs:
            split = min(departs.values())
        if departs and split >= len(rep.points) - 1:
            log.warning("airway map %s: a path lies along another one; it adds nothing, dropped", where)
            stack.append((members[1:], start, parent, first))
            continue
        leaving = [k for k in departs if rep.arc[departs[k]] <= rep.arc[split] + jitter_mm]
        redundant = [
            k
            for k in leaving
            if _departure(items[k], rep, start[k], tol_mm, persist_mm) >= len(items[k].points) - 1
        ]
        if redundant:
            log.warning("airway map %s: %d path(s) lie along another one; dropped", where, len(redundant))
            members = [k for k in members if k not in redundant]
            stack.append((members, start, parent, first))
            continue
        points = rep.points[start[r] : split + 1]
        rad = None if rep.radii is None else rep.radii[start[r] : split + 1]
        if first is not None:
            points = np.concatenate([first[None], points[1:]])
        if len(points) < 2 or rep.arc[split] - rep.arc[start[r]] < tol_mm:
            raise MapError(
                f"airway map {where}: paths part within {tol_mm} mm of "
                + (
                    "their common end: branches, not paths from the trachea to each leaf?"
                    if parent is None
                    else f"a bifurcation at {np.round(points[0], 1).tolist()}"
                )
            )
        row_id = len(rows)
        rows.append({"id": row_id, "parent": parent, "points": points, "radii": rad, "per_point": True})
        if not departs:
            continue
        fork = points[-1]
        groups = [[r, *[k for k in members[1:] if k not in leaving]]]
        pending = list(leaving)
        while pending:
            g = pending[0]
            g_start = _closest_index(items[g], fork, start[g])
            together = [
                k
                for k in pending[1:]
                if items[g].arc[_departure(items[g], items[k], g_start, tol_mm, persist_mm)]
                > items[g].arc[g_start] + jitter_mm
            ]
            groups.append([g, *together])
            pending = [k for k in pending[1:] if k not in together]
        for group in reversed(groups):
            starts = {k: _closest_index(items[k], fork, start[k]) for k in group}
            stack.append((group, starts, row_id, fork))
    return rows  # a parent's row always comes before its children's


def _load_polylines(
    paths: list[Path],
    surface: str | Path | tuple[np.ndarray, np.ndarray] | None,
    frame: str | None,
    source: str,
    tol_mm: float = 1.0,
) -> AirwayMap:
    frame = _polyline_frame(paths, frame, source)
    polylines: list[np.ndarray] = []
    radii: list[np.ndarray] | None = []
    for p in paths:
        if p.suffix.lower() == ".obj":
            lines, r = read_obj_polylines(p), None
        else:
            lines, r = read_vtk_polylines(p)
        polylines += lines
        radii = radii + r if (radii is not None and r is not None) else None
    axes = frame_axes(frame)
    rows = branches_from_paths(polylines, radii, tol_mm, None if axes is None else axes[1], source)
    surface_arrays = load_surface_arrays(surface, source, frame) if surface is not None else None
    if surface_arrays is not None and any(row["radii"] is None for row in rows):
        probe = SurfaceProbe(surface_arrays)
        for row in rows:
            if row["radii"] is None:
                row["radii"] = probe.radii(row["points"])
    _fill_default_radii(rows, source)
    log.info("airway map %s: %d paths -> %d branches", source, len(polylines), len(rows))
    return _build(rows, source, frame, surface_arrays, renumber=True)
