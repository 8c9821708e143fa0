"""A small pose graph over GTSAM's iSAM2: keyframe poses linked by relative-pose edges, solved incrementally.

See docs/decisions.md, "Pose graph: GTSAM's iSAM2, not a hand-written solver".
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.errors import ConfigError

# The Cauchy loss's scale for loop edges, in sigmas: within about this, an edge counts fully.
ROBUST_SCALE = 3.0
PRIOR_SIGMA = 1e-6  # node 0, mm and rad: fixed


@dataclasses.dataclass(frozen=True)
class Edge:
    i: int
    j: int
    T_i_j: np.ndarray  # (4, 4): node j in node i's frame, as measured
    sigma_mm: float
    sigma_deg: float
    kind: str = "odometry"  # or "loop", which gets the robust loss


def _gtsam():
    try:
        import gtsam
    except ImportError as exc:  # an optional extra: only the VO's --loops needs it
        raise ConfigError(
            "loop closure needs GTSAM: pip install 'bronchovo[loops]' (or '.[all]' from a checkout)"
        ) from exc
    return gtsam


class PoseGraph:
    """``add_node(T) -> index``; ``add_edge(edge)``; ``solve()`` folds them in; ``pose(i)`` reads one.

    Each node is a camera pose ``T_world_node``; each edge measures node j in node
    i's frame, ``T_i_j``, with standard deviations in millimetres and degrees. Node
    0 is held by a tight prior (the graph's frame is the first node's). Loop edges
    sit under a Cauchy loss, so one wrong loop bends the graph little instead of
    tearing it. iSAM2 relinearises only what a new edge touches: a graph that gains
    one node and one edge a step costs about the same at its thousandth node as at
    its tenth, and a loop edge is absorbed in one update instead of a full solve.
    """

    def __init__(self) -> None:
        self._g = _gtsam()
        params = self._g.ISAM2Params()
        # Relinearise at every update (GTSAM's default waits 10): a loop edge's robust weight is
        # re-evaluated as the graph moves toward it, so the correction converges in a few updates.
        params.relinearizeSkip = 1
        self._isam = self._g.ISAM2(params)
        self._new_factors = self._g.NonlinearFactorGraph()
        self._new_values = self._g.Values()
        self._estimate = None
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add_node(self, T_world_node: np.ndarray) -> int:
        """A new node at this initial pose; it is placed by the next ``solve``."""
        g = self._g
        pose = g.Pose3(np.asarray(T_world_node, dtype=np.float64))
        self._new_values.insert(self._n, pose)
        if self._n == 0:
            noise = g.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
            self._new_factors.add(g.PriorFactorPose3(0, pose, noise))
        self._n += 1
        return self._n - 1

    def add_edge(self, edge: Edge) -> None:
        if not (0 <= edge.i < self._n and 0 <= edge.j < self._n) or edge.i == edge.j:
            raise ValueError(f"edge {edge.i} -> {edge.j}: the graph has nodes 0..{self._n - 1}")
        if edge.sigma_mm <= 0 or edge.sigma_deg <= 0:
            raise ValueError(f"edge {edge.i} -> {edge.j}: sigmas must be > 0")
        g = self._g
        # GTSAM orders a Pose3's tangent space rotation first, then translation.
        sigmas = np.r_[[np.radians(edge.sigma_deg)] * 3, [edge.sigma_mm] * 3]
        noise = g.noiseModel.Diagonal.Sigmas(sigmas)
        if edge.kind == "loop":
            noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Cauchy.Create(ROBUST_SCALE), noise)
        measured = g.Pose3(np.asarray(edge.T_i_j, dtype=np.float64))
        self._new_factors.add(g.BetweenFactorPose3(edge.i, edge.j, measured, noise))

    def solve(self, extra_iterations: int = 0) -> None:
        """Fold the new nodes and edges into the estimate; ``extra_iterations`` relinearise further
        (after a loop edge, whose correction reaches far back along the chain)."""
        self._isam.update(self._new_factors, self._new_values)
        for _ in range(extra_iterations):
            self._isam.update()
        self._new_factors = self._g.NonlinearFactorGraph()
        self._new_values = self._g.Values()
        self._estimate = self._isam.calculateEstimate()

    def pose(self, i: int) -> np.ndarray:
        """Node i's pose as last solved (4x4)."""
        if self._estimate is None or not self._estimate.exists(i):
            raise ValueError(f"node {i} has not been solved yet")
        return np.array(self._estimate.atPose3(i).matrix())
