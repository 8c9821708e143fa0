"""Our ATE and RPE against evo's, on random trajectories and on a simulated fly-through."""

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation

from evaluation.metrics import associate, ate, frame_pairs, rpe, time_pairs, umeyama_sim3
from sim.trajectory import fly_through
from sim.tree import TreeParams, generate_tree


def _random_walk(rng, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0, 1.0, (n, 3)), 0)
    return T


def _estimate_of(T_ref, rng, scale=0.4, noise_mm=0.5, noise_rad=0.02, drift_mm=0.01):
    """A monocular-looking estimate: other scale, other frame, noise and drift."""
    n = len(T_ref)
    A = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    T = T_ref.copy()
    T[:, :3, :3] = A @ T_ref[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, noise_rad, (n, 3))).as_matrix()
    drift = np.cumsum(rng.normal(0, drift_mm, (n, 3)), 0) * np.arange(n)[:, None] ** 0.5
    T[:, :3, 3] = scale * (T_ref[:, :3, 3] + rng.normal(0, noise_mm, (n, 3)) + drift) @ A.T + rng.normal(
        0, 50, 3
    )
    return T


def _fly_through():
    tree = generate_tree(3, TreeParams(generations=4))
    return fly_through(tree, seed=3, duration_s=40.0, fps=10.0).T_world_cam


def _cases():
    rng = np.random.default_rng(42)
    for k in range(4):
        ref = _random_walk(rng, 150 + 50 * k)
        yield f"random{k}", ref, _estimate_of(ref, rng)
    ref = _fly_through()
    yield "fly-through", ref, _estimate_of(ref, rng, scale=2.5)


CASES = list(_cases())


def _evo(T_est, T_ref):
    t = np.arange(len(T_ref)) * 0.1
    ref = PoseTrajectory3D(poses_se3=list(T_ref), timestamps=t)
    est = PoseTrajectory3D(poses_se3=list(T_est), timestamps=t)
    est.align(ref, correct_scale=True)
    return ref, est


@pytest.mark.parametrize("name, T_ref, T_est", CASES, ids=[c[0] for c in CASES])
def test_ate_matches_evo(name, T_ref, T_est):
    ref, est = _evo(T_est, T_ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = ate(T_est[:, :3, 3], T_ref[:, :3, 3])
    for stat, value in (
        ("rmse", ours.rmse_mm),
        ("mean", ours.mean_mm),
        ("median", ours.median_mm),
        ("max", ours.max_mm),
    ):
        assert value == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType(stat)), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("name, T_ref, T_est", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("delta", [1, 10])
def test_rpe_matches_evo(name, T_ref, T_est, delta):
    ref, est = _evo(T_est, T_ref)
    ours = rpe(
        T_est, T_ref, frame_pairs(len(T_ref), delta), scale=ate(T_est[:, :3, 3], T_ref[:, :3, 3]).scale
    )
    for relation, values in (
        (evo_metrics.PoseRelation.rotation_angle_deg, ours.rotation_deg),
        (evo_metrics.PoseRelation.translation_part, ours.translation_mm),
    ):
        theirs = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames)
        theirs.process_data((ref, est))
        assert np.allclose(values, theirs.error, rtol=1e-7, atol=1e-7)


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 10, (50, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    y = 2.5 * x @ R.T + [1.0, 2.0, 3.0]
    s = umeyama_sim3(x, y)
    assert s.scale == pytest.approx(2.5) and np.allclose(s.R, R) and np.allclose(s.t, [1, 2, 3])
    assert ate(x, y).rmse_mm == pytest.approx(0.0, abs=1e-9)
    assert ate(x, y, with_scale=False).rmse_mm > 1.0


def test_time_pairs_and_association():
    t = np.array([0.0, 0.1, 0.2, 0.35, 0.5, 0.6])
    assert time_pairs(t, 0.2) == [(0, 2), (2, 4)]
    est_t = np.array([0.001, 0.099, 0.2, 0.31, 0.51])
    i, j = associate(est_t, t, max_diff_s=0.02)
    assert list(i) == [0, 1, 2, 4] and list(j) == [0, 1, 2, 4]  # 0.31 is 0.04 from 0.35: left out
    with pytest.raises(ValueError):
        frame_pairs(10, 0)
