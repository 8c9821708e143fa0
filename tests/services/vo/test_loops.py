"""Loop closure: the pose graph, place recognition and the causal correction of the VO's poses."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.vo.core import VoCore
from services.vo.loops import LOOP_ITERATIONS, LoopCloser, LoopConfig
from services.vo.places import PlaceRecognizer
from services.vo.pose_graph import Edge, PoseGraph
from shared.geometry import invert

pytest.importorskip("gtsam")


def _chain(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A camera path of n poses, 1 mm apart, turning a little each step."""
    T, out = np.eye(4), []
    for _ in range(n):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.02, 3)).as_matrix()
        step[:3, 3] = [0.0, 0.0, 1.0]
        T = T @ step
        out.append(T.copy())
    return out


def _odometry_edge(graph: PoseGraph, poses: list[np.ndarray], k: int) -> None:
    """Node k - 1 to node k, with the loop closer's own odometry sigmas for a 1 mm step."""
    c = LoopConfig()
    sigma_mm = c.odometry_sigma_mm + c.odometry_sigma_share * 1.0
    sigma_deg = c.odometry_sigma_deg + c.odometry_deg_per_mm * 1.0
    graph.add_edge(Edge(k - 1, k, invert(poses[k - 1]) @ poses[k], sigma_mm, sigma_deg))


def _drifted(truth: list[np.ndarray], mm_per_node: float) -> list[np.ndarray]:
    """The same path as a drifting odometry gives it: each step a little too long sideways."""
    out = []
    for k, T in enumerate(truth):
        D = T.copy()
        D[:3, 3] += [mm_per_node * k, 0.0, 0.0]
        out.append(D)
    return out


def test_a_loop_edge_pulls_a_drifted_chain_back_and_node_0_stays():
    truth = _chain(120, np.random.default_rng(0))
    odometry = _drifted(truth, 0.25)  # 30 mm off at the end
    graph = PoseGraph()
    for k, T in enumerate(odometry):
        graph.add_node(T)
        if k:
            _odometry_edge(graph, odometry, k)
    graph.solve()
    assert np.linalg.norm(graph.pose(119)[:3, 3] - truth[119][:3, 3]) > 25.0  # odometry alone
    c = LoopConfig()
    graph.add_edge(Edge(0, 119, invert(truth[0]) @ truth[119], c.loop_sigma_mm, c.loop_sigma_deg, "loop"))
    graph.solve(extra_iterations=LOOP_ITERATIONS)
    assert np.linalg.norm(graph.pose(119)[:3, 3] - truth[119][:3, 3]) < 2.0
    assert np.allclose(graph.pose(0), odometry[0], atol=1e-6)


def test_a_wrong_loop_edge_bends_the_graph_less_than_its_error():
    truth = _chain(60, np.random.default_rng(1))
    graph = PoseGraph()
    for k, T in enumerate(truth):
        graph.add_node(T)
        if k:
            _odometry_edge(graph, truth, k)
    wrong = invert(truth[0]) @ truth[59]
    wrong[:3, 3] += [40.0, 0.0, 0.0]  # two carinas 40 mm apart that looked alike
    graph.add_edge(Edge(0, 59, wrong, 1.0, 2.0, "loop"))
    graph.solve(extra_iterations=LOOP_ITERATIONS)
    # Under the Cauchy loss the odometry wins; without it the end would move tens of mm.
    assert np.linalg.norm(graph.pose(59)[:3, 3] - truth[59][:3, 3]) < 10.0


def test_edges_between_unknown_nodes_or_with_no_sigma_are_refused():
    graph = PoseGraph()
    graph.add_node(np.eye(4))
    with pytest.raises(ValueError, match="nodes 0..0"):
        graph.add_edge(Edge(0, 1, np.eye(4), 1.0, 1.0))
    graph.add_node(np.eye(4))
    with pytest.raises(ValueError, match="sigmas"):
        graph.add_edge(Edge(0, 1, np.eye(4), 0.0, 1.0))


def _place(recognizer, sim_run, i, t_s=None):
    place = recognizer.make_place(sim_run.frames[i].seq, sim_run.t_s[i] if t_s is None else t_s,
                                  sim_run.gray(i), None)  # fmt: skip
    recognizer.set_depth(place, sim_run.depth_mm[i])
    return place


def test_a_view_from_nearly_the_same_pose_is_recognised_with_its_relative_pose(sim_run):
    recognizer = PlaceRecognizer(sim_run.frames[0].K)
    old, query = _place(recognizer, sim_run, 40), _place(recognizer, sim_run, 41)
    found = recognizer.recognise(query, [old])
    assert found is not None and found.place is old
    T_true = invert(sim_run.T_world_cam[40]) @ sim_run.T_world_cam[41]
    assert np.linalg.norm(found.T_place_query[:3, 3] - T_true[:3, 3]) < 0.5


def test_a_view_from_far_along_the_airway_is_not_recognised(sim_run):
    recognizer = PlaceRecognizer(sim_run.frames[0].K)
    far = [_place(recognizer, sim_run, i) for i in (0, 5, 10)]  # 13-21 mm before the query
    assert recognizer.recognise(_place(recognizer, sim_run, 70), far) is None


def test_a_place_without_its_depth_map_is_not_a_candidate(sim_run):
    recognizer = PlaceRecognizer(sim_run.frames[0].K)
    old = recognizer.make_place(0, 0.0, sim_run.gray(40), None)
    assert recognizer.recognise(_place(recognizer, sim_run, 41), [old]) is None


def _pass(closer, sim_run, frames, t0_s, poses, seq0=0):
    """The frames again, as a later pass over the same airway: later seqs and stamps."""
    out = []
    for i in frames:
        seq, t_s = seq0 + sim_run.frames[i].seq, t0_s + sim_run.t_s[i]
        out.append(closer.correct(seq, t_s, sim_run.gray(i), None, poses[i], True))
        closer.add_depth(seq, sim_run.depth_mm[i])
    return out


def test_a_revisit_with_drifted_odometry_is_closed_and_the_pose_corrected(sim_run):
    """The scope passes the same 4 s of airway twice; the second time the VO is 15 mm off."""
    closer = LoopCloser(sim_run.frames[0].K, LoopConfig(min_age_s=8.0))
    frames = range(20, 60)
    first = _pass(closer, sim_run, frames, 0.0, sim_run.T_world_cam)
    assert np.allclose(first[-1], sim_run.T_world_cam[59])  # nothing to correct yet
    drifted = sim_run.T_world_cam.copy()
    drifted[:, :3, 3] += [15.0, 0.0, 0.0]
    second = _pass(closer, sim_run, frames, 20.0, drifted, seq0=1000)
    assert closer.counters.closures >= 1
    assert all(c.old_seq < 1000 <= c.seq for c in closer.closures)  # the second pass, seen from the first
    error_mm = np.linalg.norm(second[-1][:3, 3] - sim_run.T_world_cam[59][:3, 3])
    assert error_mm < 5.0, f"still {error_mm:.1f} mm off after {closer.counters.closures} closures"


def test_a_revisit_farther_off_than_the_odometry_could_have_drifted_is_refused(sim_run):
    """The same views, but the VO puts the second pass 80 mm off after about 100 mm of path: no
    drift of half the path does that, a view of another airway that looks the same does (seen on
    a tuning seed: closures between places 46-84 mm apart)."""
    closer = LoopCloser(sim_run.frames[0].K, LoopConfig(min_age_s=8.0))
    frames = range(20, 60)
    _pass(closer, sim_run, frames, 0.0, sim_run.T_world_cam)
    far = sim_run.T_world_cam.copy()
    far[:, :3, 3] += [0.0, 80.0, 0.0]
    _pass(closer, sim_run, frames, 20.0, far, seq0=1000)
    assert closer.counters.gated >= 1 and not closer.closures


def test_places_that_are_too_recent_are_never_closed_against(sim_run):
    closer = LoopCloser(sim_run.frames[0].K, LoopConfig(min_age_s=8.0))
    _pass(closer, sim_run, range(0, 60), 0.0, sim_run.T_world_cam)  # 6 s, all one pass
    assert closer.counters.places > 5 and closer.counters.queries == 0 and not closer.closures


def test_the_vo_core_with_loops_publishes_the_vo_pose_until_a_closure(sim_run):
    plain, looped = VoCore(), VoCore(loop_config=LoopConfig())
    for i, frame in enumerate(sim_run.frames[:30]):
        if i:
            plain.update_depth(sim_run.depth_message(i - 1))
            looped.update_depth(sim_run.depth_message(i - 1))
        a, _ = plain.update_frame(frame)
        b, _ = looped.update_frame(frame)
        assert np.allclose(a.T_world_cam, b.T_world_cam)
    assert looped.loops.counters.places > 0 and looped.counters.loops_s > 0
    assert plain.loops is None


def test_the_vo_service_closes_loops_only_when_asked():
    from services.vo.__main__ import build_core, build_parser

    assert build_core(build_parser().parse_args([])).loop_config is None
    assert build_core(build_parser().parse_args(["--loops"])).loop_config == LoopConfig()


def test_one_recognition_alone_is_not_a_closure_until_the_next_place_confirms_it(sim_run):
    closer = LoopCloser(sim_run.frames[0].K, LoopConfig(min_age_s=8.0))
    _pass(closer, sim_run, range(20, 60), 0.0, sim_run.T_world_cam)
    _pass(closer, sim_run, [40], 20.0, sim_run.T_world_cam, seq0=1000)  # one glimpse of the old place
    assert closer.counters.unconfirmed == 1 and not closer.closures
    _pass(closer, sim_run, [41, 42, 43, 44, 45, 46], 20.6, sim_run.T_world_cam, seq0=2000)
    assert closer.closures, "the places after it, seen where the odometry has them, confirm it"
