"""Ray casting against the airway mesh with Embree (through embreex)."""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.mesh import AirwayMesh

# Embree reports a miss with a huge tfar; anything beyond this is no hit.
MISS_T = 1e20


@dataclasses.dataclass(frozen=True)
class Hits:
    t: np.ndarray  # (N,) ray length to the hit, mm; inf where the ray escaped
    face: np.ndarray  # (N,) triangle index, -1 on a miss
    bary: np.ndarray  # (N, 3) barycentric weights of the triangle's three vertices

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


class RayCaster:
    def __init__(self, mesh: AirwayMesh) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.mesh = mesh
        self._scene = rtcore_scene.EmbreeScene()
        triangles = mesh.vertices[mesh.faces].astype(np.float32)
        TriangleMesh(self._scene, triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        out = self._scene.run(
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        face = np.asarray(out["primID"], dtype=np.int64)
        t = np.asarray(out["tfar"], dtype=np.float64)
        miss = (face < 0) | (t > MISS_T)
        face = np.where(miss, -1, face)
        t = np.where(miss, np.inf, t)
        u = np.asarray(out["u"], dtype=np.float32)
        v = np.asarray(out["v"], dtype=np.float32)
        bary = np.stack([1.0 - u - v, u, v], axis=1)
        return Hits(t, face, bary)

    def interpolate(self, attribute: np.ndarray, hits: Hits) -> np.ndarray:
        """A per-vertex attribute at the hit points (zeros where rays missed)."""
        face = np.where(hits.hit, hits.face, 0)
        corners = attribute[self.mesh.faces[face]]  # (N, 3, ...) values at the triangle's vertices
        weights = hits.bary.astype(attribute.dtype, copy=False)
        value = np.einsum("nk,nk...->n...", weights, corners)
        value[~hits.hit] = 0
        return value

    def nearest_vertex_value(self, attribute: np.ndarray, hits: Hits) -> np.ndarray:
        """A per-vertex attribute of the hit triangle's dominant vertex (for ids that must not blend)."""
        face = np.where(hits.hit, hits.face, 0)
        corner = np.argmax(hits.bary, axis=1)
        value = attribute[self.mesh.faces[face, corner]]
        return np.where(hits.hit, value, -1) if value.dtype.kind in "iu" else value
