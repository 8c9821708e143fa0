"""Drift correction on revisits: places, loop closures and a causal pose-graph correction of the VO.

The scope passes the same carinas again and again: it backs out of a leaf
along the airway it came in by, looking the same way, and advances again past
the carina it backed out to. The VO knows none of this, so its drift grows
with the path; :class:`LoopCloser` corrects the poses it publishes by the revisits it recognises.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from services.vo.places import Place, PlaceConfig, PlaceRecognizer, Recognition
from services.vo.pose_graph import Edge, PoseGraph
from shared.geometry import invert, rotation_angle

log = logging.getLogger(__name__)

LOOP_ITERATIONS = 10  # iSAM2 relinearisations after a loop edge


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    place_every_s: float = 0.5
    place_every_mm: float = 1.0
    place_every_deg: float = 5.0
    min_age_s: float = 8.0  # a closure reaches at least this far back (a pause is no revisit)
    odometry_sigma_mm: float = 0.2  # an odometry edge's sigma: this, plus a share of the step
    odometry_sigma_share: float = 0.1
    odometry_sigma_deg: float = 0.5  # and this, plus degrees per mm of the step
    odometry_deg_per_mm: float = 0.2
    lost_sigma_mm: float = 20.0  # across a VO loss the odometry says little
    lost_sigma_deg: float = 30.0
    loop_sigma_mm: float = 1.0
    loop_sigma_deg: float = 2.0
    gate_mm: float = 10.0  # the drift gate (see LoopCloser._recognise): this plus a share of the path
    # Half, not all, of the path: with all of it no drift the path itself allowed was ever refused,
    # and on tuning seeds 100-103 (120 s) 5 of 33 closures joined places 46-84 mm apart; with half,
    # none of 26 did, and the mean ATE of the flow VO with loops was about the same (41.4 against
    # 40.7 mm: seed 101 gained 7 mm, 100 lost 10 mm with two true closures fewer).
    gate_share: float = 0.5
    consistency_mm: float = 3.0  # two successive recognitions must agree this well to be closures
    consistency_deg: float = 8.0
    places: PlaceConfig = dataclasses.field(default_factory=PlaceConfig)


@dataclasses.dataclass(frozen=True)
class Closure:
    """An accepted loop closure: the new place (``seq``) seen from an old one (``old_seq``)."""

    seq: int
    old_seq: int
    T_old_new: np.ndarray  # (4, 4) mm, measured
    inliers: int
    correction_mm: float  # how far the closure moved the newest place


@dataclasses.dataclass
class LoopCounters:
    places: int = 0
    queries: int = 0  # places compared with older ones
    closures: int = 0
    gated: int = 0  # recognitions refused by the drift gate
    unconfirmed: int = 0  # recognitions the place before did not confirm
    solve_s: float = 0.0


class LoopCloser:
    """``correct(seq, t_s, gray, T_world_cam_raw, tracking) -> T_world_cam``; ``add_depth(seq, depth)``.

    It keeps the VO's *raw* poses and publishes corrected ones:

    - every ``place_every_s``, once the VO has moved ``place_every_mm`` or turned
      ``place_every_deg`` since the last place, the frame becomes a place: a node
      of the pose graph at its raw pose, linked to the previous place by the VO's
      relative pose (an *odometry* edge, its sigma growing with the step; across
      a VO loss, where the VO only holds its pose, a loose one);
    - each new place is recognised against the places at least ``min_age_s``
      older (:mod:`services.vo.places`); a recognition adds a *loop* edge, the
      measured pose of the new place in the old one;
    - the graph (:mod:`services.vo.pose_graph`) is solved after each loop edge,
      and the correction ``C = T_solved(newest) T_raw(newest)^-1`` is applied to
      every pose from then on: ``T_published = C T_raw``. Causal: a pose is
      corrected by what came before it only, and the poses already published
      stay as they were.

    Only the published pose changes; the VO's own map and its raw poses are left
    alone, so a closure cannot break its tracking.
    """

    def __init__(self, K: np.ndarray, config: LoopConfig | None = None) -> None:
        self.config = config or LoopConfig()
        self.recognizer = PlaceRecognizer(K, self.config.places)
        self.graph = PoseGraph()
        self.places: list[Place] = []
        self.closures: list[Closure] = []
        self.counters = LoopCounters()
        self._raw: list[np.ndarray] = []  # each place's raw VO pose
        self._path_mm: list[float] = []  # the VO's path length from the first place to each place
        self.correction = np.eye(4)  # world (corrected) from world (raw)
        self._lost_since_place = False
        # The last place's recognition, if it had one: (new node, old node, Recognition, added).
        self._last_recognition: tuple[int, int, Recognition, bool] | None = None

    @property
    def mask(self) -> np.ndarray | None:
        return self.recognizer.mask

    @mask.setter
    def mask(self, value: np.ndarray | None) -> None:
        self.recognizer.mask = value

    def gap(self) -> None:
        """Frames went missing (the seqs jumped): the odometry to the next place is a loose one."""
        self._lost_since_place = True

    def add_depth(self, seq: int, depth_mm: np.ndarray) -> None:
        """A frame's own depth map: the place of that frame (if it is one) gets its 3D points."""
        for place in reversed(self.places[-8:]):
            if place.seq == seq and place.points_cam is None:
                self.recognizer.set_depth(place, depth_mm)

    def correct(
        self,
        seq: int,
        t_s: float,
        gray: np.ndarray,
        valid: np.ndarray | None,
        T_world_cam_raw: np.ndarray,
        tracking: bool,
    ) -> np.ndarray:
        """The frame's corrected pose, after making it a place (and closing a loop) if it is due."""
        self._lost_since_place |= not tracking
        if tracking and self._due(t_s, T_world_cam_raw):
            self._add_place(seq, t_s, gray, valid, T_world_cam_raw)
        return self.correction @ T_world_cam_raw

    def _due(self, t_s: float, T_raw: np.ndarray) -> bool:
        if not self.places:
            return True
        c = self.config
        if t_s - self.places[-1].t_s < c.place_every_s:
            return False
        moved_mm, turned_deg = _step(self._raw[-1], T_raw)
        return moved_mm >= c.place_every_mm or turned_deg >= c.place_every_deg

    def _add_place(self, seq: int, t_s: float, gray, valid, T_raw: np.ndarray) -> None:
        c = self.config
        place = self.recognizer.make_place(seq, t_s, gray, valid)
        node = self.graph.add_node(self.correction @ T_raw)
        path_mm = 0.0
        if node > 0:
            moved_mm, _ = _step(self._raw[-1], T_raw)
            path_mm = self._path_mm[-1] + moved_mm
            if self._lost_since_place:
                sigma_mm, sigma_deg = c.lost_sigma_mm, c.lost_sigma_deg
            else:
                sigma_mm = c.odometry_sigma_mm + c.odometry_sigma_share * moved_mm
                sigma_deg = c.odometry_sigma_deg + c.odometry_deg_per_mm * moved_mm
            self.graph.add_edge(Edge(node - 1, node, invert(self._raw[-1]) @ T_raw, sigma_mm, sigma_deg))
        self.places.append(place)
        self._raw.append(np.array(T_raw, dtype=np.float64))
        self._path_mm.append(path_mm)
        self._lost_since_place = False
        self.counters.places += 1
        closures = self._recognise(place, node)
        start = time.perf_counter()
        self.graph.solve(extra_iterations=LOOP_ITERATIONS if closures else 0)
        self.counters.solve_s += time.perf_counter() - start
        before = self.correction @ T_raw
        after = self.graph.pose(node)
        self.correction = after @ invert(T_raw)
        moved = float(np.linalg.norm(after[:3, 3] - before[:3, 3]))
        for closure in closures:
            self.closures.append(dataclasses.replace(closure, correction_mm=moved))
            self.counters.closures += 1
            log.debug("loop closed: place %d seen from %d (%d inliers), moved %.1f mm", closure.seq,
                      closure.old_seq, closure.inliers, moved)  # fmt: skip

    def _recognise(self, place: Place, node: int) -> list[Closure]:
        """Compare the new place with the old ones; the loop edges of the closures it confirms.

        A recognition is *confirmed* when the place before this one was recognised too and the two
        agree (:meth:`_consistent`); then both loop edges go in (the earlier one if it is not in
        yet). Two views of different carinas can agree by chance once; two in a row, placed where
        the VO's short odometry between them says, hardly.
        """
        c = self.config
        old = [p for p in self.places[:-1] if place.t_s - p.t_s >= c.min_age_s]
        last, self._last_recognition = self._last_recognition, None
        if not old:
            return []
        self.counters.queries += 1
        found = self.recognizer.recognise(place, old)
        if found is None:
            return []
        old_node = self.places.index(found.place)
        # The drift gate: the closure may move the new place at most this far from where the
        # corrected VO has it, a few mm plus a share of the path driven since the old place.
        implied = self.graph.pose(old_node) @ found.T_place_query
        jump_mm = float(np.linalg.norm(implied[:3, 3] - (self.correction @ self._raw[node])[:3, 3]))
        allowed_mm = c.gate_mm + c.gate_share * (self._path_mm[node] - self._path_mm[old_node])
        if jump_mm > allowed_mm:
            self.counters.gated += 1
            return []
        self._last_recognition = (node, old_node, found, False)
        if last is None or last[0] != node - 1 or not self._consistent(last, self._last_recognition):
            self.counters.unconfirmed += 1
            return []
        out = []
        for new_node, old_k, rec, added in (last, self._last_recognition):
            if not added:
                self.graph.add_edge(
                    Edge(old_k, new_node, rec.T_place_query, c.loop_sigma_mm, c.loop_sigma_deg, "loop")
                )
                seq = self.places[new_node].seq
                out.append(Closure(seq, rec.place.seq, rec.T_place_query, rec.inliers, 0.0))
        self._last_recognition = (node, old_node, found, True)
        return out

    def _consistent(self, a: tuple, b: tuple) -> bool:
        """Two recognitions of successive places agree: the second new place, reached from the first
        old place along the old places' odometry, lies where it does along the new places' odometry,
        within ``consistency_mm`` and ``consistency_deg``. Raw odometry on both sides: over a few
        places it hardly drifts, while the solved old poses bend with every closure."""
        (new_a, old_a, rec_a, _), (new_b, old_b, rec_b, _) = a, b
        via_old = invert(self._raw[old_a]) @ self._raw[old_b] @ rec_b.T_place_query
        via_new = rec_a.T_place_query @ invert(self._raw[new_a]) @ self._raw[new_b]
        moved_mm, turned_deg = _step(via_old, via_new)
        return moved_mm <= self.config.consistency_mm and turned_deg <= self.config.consistency_deg


def _step(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """How far (mm) and how much (degrees) the camera moved from pose a to pose b."""
    turned = np.degrees(rotation_angle(T_a[:3, :3].T @ T_b[:3, :3]))
    return float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3])), float(turned)
