"""The airway as one watertight lumen wall: a triangle mesh with per-vertex airway coordinates.

A procedural tree becomes an :class:`AirwayMesh` through :func:`mesh_from_tree`; an external
surface through :func:`load_surface`, so real CT- or phantom-derived airways render the same way.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from shared import vtk_legacy
from shared.errors import BronchovoError, ConfigError
from shared.geometry import orthonormal_frame
from sim.tree import AirwayTree, Branch

log = logging.getLogger(__name__)

MESH_FORMAT_VERSION = 4
BLOCK_VOXELS = 48


class MeshError(BronchovoError):
    """A surface that cannot be built or loaded."""


@dataclasses.dataclass(frozen=True, eq=False)
class AirwayMesh:
    """The lumen wall as a triangle mesh, with per-vertex airway coordinates.

    Every vertex carries where it is in the airway: its branch, the distance
    along the branch axis (s, mm), the angle around it (theta) and the local
    radius. The renderer maps cartilage rings and vessel texture with them, and
    the labeller tells lumens apart with the branch id.
    """

    vertices: np.ndarray  # (V, 3) mm, world
    faces: np.ndarray  # (F, 3) int32
    normals: np.ndarray  # (V, 3) unit, pointing into the lumen (toward the camera)
    branch: np.ndarray  # (V,) int32 branch id, -1 where no centreline is known
    s_mm: np.ndarray  # (V,) distance along the branch axis from the branch start
    theta: np.ndarray  # (V,) angle around the branch axis, rad
    radius_mm: np.ndarray  # (V,) local lumen radius
    axis: np.ndarray  # (V, 3) unit branch direction
    s_path_mm: (
        np.ndarray
    )  # (V,) distance along the centreline from the trachea's start: continuous at junctions
    ring_phase: (
        np.ndarray
    )  # (V,) cartilage rings passed since the trachea's start (spacing scales with diameter)
    tree: AirwayTree | None = None  # the centreline, when known

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def save(self, path: Path) -> None:
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "tree"}
        np.savez_compressed(path, **arrays)

    @classmethod
    def load_cache(cls, path: Path, tree: AirwayTree | None) -> AirwayMesh:
        with np.load(path) as data:
            return cls(**{k: data[k] for k in data.files}, tree=tree)


def round_cone_distance(points: np.ndarray, branch: Branch) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the tube surface (negative inside) and the axial parameter t in [0, 1]."""
    a, ab = branch.start, branch.end - branch.start
    t = np.clip(((points - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return np.linalg.norm(points - closest, axis=1) - branch.radius_at(t), t


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * k * 0.25


def tree_sdf(points: np.ndarray, branches: list[Branch], blend_mm: float) -> np.ndarray:
    """Signed distance to the lumen wall, negative inside the airway."""
    out = np.full(len(points), np.inf)
    for b in branches:
        d, _ = round_cone_distance(points, b)
        out = d if not np.isfinite(out).any() else _smooth_min(out, d, blend_mm)
    return out


def _branch_box(b: Branch, pad: float) -> tuple[np.ndarray, np.ndarray]:
    r = max(b.radius_start_mm, b.radius_end_mm) + pad
    return np.minimum(b.start, b.end) - r, np.maximum(b.start, b.end) + r


def mesh_from_tree(tree: AirwayTree, voxel_mm: float = 0.5, blend_mm: float = 1.5) -> AirwayMesh:
    """March the tree's SDF into a watertight mesh, evaluating only blocks near branches.

    A signed distance field: each branch is a tapered tube (a round cone), the tubes are joined by
    a smooth minimum so that the carina is a rounded ridge and no wall stands where tubes meet, and
    marching cubes (scikit-image) meshes the zero level, block by block so that only the voxels near
    the tree are ever evaluated.
    """
    from skimage.measure import marching_cubes

    pad = blend_mm + 3 * voxel_mm
    boxes = [_branch_box(b, pad) for b in tree.branches]
    lo = np.min([bx[0] for bx in boxes], axis=0) - voxel_mm
    hi = np.max([bx[1] for bx in boxes], axis=0) + voxel_mm
    shape = np.ceil((hi - lo) / voxel_mm).astype(int) + 1
    verts_all, faces_all, offset = [], [], 0
    for ix in range(0, shape[0] - 1, BLOCK_VOXELS):
        for iy in range(0, shape[1] - 1, BLOCK_VOXELS):
            for iz in range(0, shape[2] - 1, BLOCK_VOXELS):
                start = np.array([ix, iy, iz])
                stop = np.minimum(start + BLOCK_VOXELS + 1, shape)  # one voxel of overlap
                b_lo, b_hi = lo + start * voxel_mm, lo + (stop - 1) * voxel_mm
                near = [
                    b
                    for b, (mn, mx) in zip(tree.branches, boxes, strict=True)
                    if np.all(mn <= b_hi) and np.all(mx >= b_lo)
                ]
                if not near:
                    continue
                axes = [lo[i] + np.arange(start[i], stop[i]) * voxel_mm for i in range(3)]
                grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
                sdf = tree_sdf(grid, near, blend_mm).reshape(tuple(stop - start))
                if sdf.min() >= 0 or sdf.max() <= 0:
                    continue
                verts, faces, _n, _v = marching_cubes(sdf, level=0.0, spacing=(voxel_mm,) * 3)
                verts_all.append(verts + b_lo)
                faces_all.append(faces + offset)
                offset += len(verts)
    if not verts_all:
        raise MeshError("the tree produced no surface")
    vertices, faces = _merge(np.concatenate(verts_all), np.concatenate(faces_all))
    return _with_attributes(vertices, faces, tree)


def _merge(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Join the vertices that neighbouring blocks both produced, and drop degenerate faces."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices(digits_vertex=6)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32)


def _inward_normals(vertices: np.ndarray, faces: np.ndarray, toward: np.ndarray | None) -> np.ndarray:
    """Vertex normals oriented into the lumen.

    ``toward`` gives, per vertex, a point inside the lumen (its axis point);
    without it, the mesh is taken as closed around the lumen, whose outward
    normals are flipped.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    if toward is not None:
        inward_votes = np.einsum("ij,ij->i", normals, toward - vertices)
        if np.median(inward_votes) < 0:
            normals = -normals
    else:
        trimesh.repair.fix_normals(mesh)
        normals = -np.asarray(mesh.vertex_normals, dtype=np.float64)
    return normals


def airway_coordinates(vertices: np.ndarray, tree: AirwayTree, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Each vertex's nearest branch and its (s, theta, radius, axis) on that branch."""
    n = len(vertices)
    best = np.full(n, np.inf)
    branch = np.full(n, -1, dtype=np.int32)
    t_best = np.zeros(n)
    for lo in range(0, n, chunk):
        p = vertices[lo : lo + chunk]
        for b in tree.branches:
            d, t = round_cone_distance(p, b)
            d = np.abs(d)
            better = d < best[lo : lo + chunk]
            best[lo : lo + chunk][better] = d[better]
            branch[lo : lo + chunk][better] = b.id
            t_best[lo : lo + chunk][better] = t[better]
    s_mm = np.zeros(n)
    s_path = np.zeros(n)
    ring_phase = np.zeros(n)
    start_s, start_phase = path_coordinates(tree)
    theta = np.zeros(n)
    radius = np.zeros(n)
    axis = np.zeros((n, 3))
    centre = np.zeros((n, 3))
    for b in tree.branches:
        m = branch == b.id
        if not m.any():
            continue
        t = t_best[m]
        # Along-axis distance without the clamp, so past a branch's end (the carina) s keeps growing
        # instead of piling up at the end, which would smear anything mapped along s.
        s_mm[m] = (vertices[m] - b.start) @ b.direction
        s_path[m] = start_s[b.id] + s_mm[m]
        ring_phase[m] = start_phase[b.id] + s_mm[m] / ring_spacing_mm(b)
        radius[m] = b.radius_at(t)
        axis[m] = b.direction
        centre[m] = b.start + t[:, None] * (b.end - b.start)
        e1, e2 = orthonormal_frame(b.direction)
        q = vertices[m] - centre[m]
        theta[m] = np.arctan2(q @ e2, q @ e1)
    return {
        "branch": branch,
        "s_mm": s_mm,
        "theta": theta,
        "radius_mm": radius,
        "axis": axis,
        "s_path_mm": s_path,
        "ring_phase": ring_phase,
        "centre": centre,
    }


# Tracheal rings sit about every 5-6 mm in an 18 mm trachea; bronchial plates scale with diameter.
RING_SPACING_PER_DIAMETER = 0.3


def ring_spacing_mm(branch: Branch) -> float:
    return max(1.0, RING_SPACING_PER_DIAMETER * 2 * branch.radius_start_mm)


def path_coordinates(tree: AirwayTree) -> tuple[dict[int, float], dict[int, float]]:
    """Each branch's start: distance along the centreline and ring count from the trachea's start."""
    start_s: dict[int, float] = {}
    start_phase: dict[int, float] = {}
    for b in sorted(tree.branches, key=lambda b: b.generation):  # parents first
        if b.parent is None:
            start_s[b.id], start_phase[b.id] = 0.0, 0.0
            continue
        p = tree[b.parent]
        # The child starts a little before the parent's end; project its start onto the parent.
        along = float(np.clip(np.dot(b.start - p.start, p.direction), 0, p.length_mm))
        start_s[b.id] = start_s[p.id] + along
        start_phase[b.id] = start_phase[p.id] + along / ring_spacing_mm(p)
    return start_s, start_phase


def _with_attributes(vertices: np.ndarray, faces: np.ndarray, tree: AirwayTree | None) -> AirwayMesh:
    if tree is None:
        n = len(vertices)
        normals = _inward_normals(vertices, faces, None)
        zeros = np.zeros(n)
        return AirwayMesh(
            vertices,
            faces,
            normals,
            np.full(n, -1, np.int32),
            zeros,
            zeros,
            zeros,
            np.zeros((n, 3)),
            zeros,
            zeros,
            None,
        )
    coords = airway_coordinates(vertices, tree)
    normals = _inward_normals(vertices, faces, coords.pop("centre"))
    return AirwayMesh(vertices, faces, normals, tree=tree, **coords)


def cache_dir(kind: str = "meshes") -> Path:
    """``$BRONCHOVO_CACHE/KIND`` (default ``~/.cache/bronchovo/KIND``), made if missing."""
    root = os.environ.get("BRONCHOVO_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "bronchovo")
    path = Path(root) / kind
    path.mkdir(parents=True, exist_ok=True)
    return path


def tree_key(tree: AirwayTree, voxel_mm: float, blend_mm: float) -> str:
    h = hashlib.sha256()
    h.update(f"{MESH_FORMAT_VERSION}:{voxel_mm}:{blend_mm}".encode())
    for b in tree.branches:
        h.update(np.concatenate([b.start, b.end, [b.radius_start_mm, b.radius_end_mm]]).tobytes())
    return h.hexdigest()[:20]


def cached_mesh_from_tree(tree: AirwayTree, voxel_mm: float = 0.5, blend_mm: float = 1.5) -> AirwayMesh:
    """:func:`mesh_from_tree`, kept on disk by the tree's geometry (building takes seconds)."""
    path = cache_dir() / f"tree-{tree_key(tree, voxel_mm, blend_mm)}.npz"
    if path.exists():
        try:
            return AirwayMesh.load_cache(path, tree)
        except (OSError, ValueError, KeyError):
            log.warning("mesh cache %s unreadable; rebuilding", path)
    mesh = mesh_from_tree(tree, voxel_mm, blend_mm)
    tmp = path.with_suffix(".tmp.npz")
    mesh.save(tmp)
    tmp.replace(path)
    return mesh


MESH_SUFFIXES = {".stl", ".obj", ".ply", ".off", ".glb", ".vtk", ".vtp", ".vtu"}


def load_surface(path: str | Path, centreline: str | Path | None = None) -> AirwayMesh:
    """An external airway surface, with an optional centreline (see :func:`load_centreline`).

    STL, OBJ, PLY, OFF, VTK go through the same type as a procedural tree, so real CT- or
    phantom-derived airways render the same way; legacy VTK POLYDATA (what 3D Slicer writes for
    models) is read by ``shared.vtk_legacy``, other VTK files by meshio.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"mesh file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ConfigError(f"mesh {path}: unsupported format {suffix}; use one of {sorted(MESH_SUFFIXES)}")
    try:
        if suffix == ".vtk" and vtk_legacy.is_polydata(path):  # 3D Slicer's models; meshio reads no POLYDATA
            poly = vtk_legacy.read(path)
            if len(poly.triangles) == 0:
                raise MeshError(f"mesh {path} has no triangles (POLYDATA with no POLYGONS or strips)")
            vertices, faces = poly.points, poly.triangles
        elif suffix in (".vtk", ".vtp", ".vtu"):
            import meshio

            m = meshio.read(path)
            tris = [c.data for c in m.cells if c.type == "triangle"]
            if not tris:
                raise MeshError(f"mesh {path} has no triangles")
            vertices, faces = np.asarray(m.points, dtype=np.float64), np.concatenate(tris)
        else:
            import trimesh

            m = trimesh.load(path, force="mesh", process=True)
            vertices, faces = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces)
    except vtk_legacy.VtkError as exc:
        raise MeshError(str(exc)) from None
    except (ValueError, OSError, KeyError, IndexError) as exc:
        raise MeshError(f"mesh {path} could not be read: {exc}") from None
    if len(faces) == 0:
        raise MeshError(f"mesh {path} has no triangles")
    vertices, faces = _merge(vertices, faces.astype(np.int32))
    tree = load_centreline(centreline) if centreline else None
    return _with_attributes(vertices, faces, tree)


def load_centreline(path: str | Path) -> AirwayTree:
    """A centreline as JSON: ``{"branches": [{"id", "parent", "points": [[x,y,z], ...], "radius": r}]}``.

    Each polyline becomes a chain of straight segments, numbered densely in the
    order of the file's ids (the first segment of each branch comes first).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        rows = data["branches"]
    except FileNotFoundError:
        raise ConfigError(f"centreline file not found: {path}") from None
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ConfigError(f"centreline {path}: expected {{'branches': [...]}}: {exc}") from None
    try:
        ids = sorted(int(r["id"]) for r in rows)
        next_id = max(ids) + 1
        last_segment: dict[int, int] = {}
        segments: dict[int, dict] = {}
        for row in sorted(rows, key=lambda r: int(r["id"])):
            pts = np.asarray(row["points"], dtype=np.float64)
            radius = float(row.get("radius", 2.0))
            parent = row.get("parent")
            prev = last_segment.get(int(parent)) if parent is not None else None
            for k in range(len(pts) - 1):
                seg_id = int(row["id"]) if k == 0 else next_id
                next_id += k > 0
                segments[seg_id] = dict(id=seg_id, parent=prev, start=pts[k], end=pts[k + 1], radius=radius)
                prev = seg_id
            last_segment[int(row["id"])] = prev
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ConfigError(f"centreline {path}: {exc}") from None
    return _tree_from_segments(segments)


def _tree_from_segments(segments: dict[int, dict]) -> AirwayTree:
    # Renumber densely in id order: AirwayTree indexes branches by id.
    order = sorted(segments)
    new_id = {old: i for i, old in enumerate(order)}
    rows = []
    for old in order:
        seg = segments[old]
        parent = None if seg["parent"] is None else new_id[seg["parent"]]
        rows.append((seg["start"], seg["end"], seg["radius"], seg["radius"], parent))
    return AirwayTree.from_segments(rows)
