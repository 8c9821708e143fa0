"""Our ATE and RPE against evo's, on random trajectories and on a simulated fly-through."""

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.transform import Rotation

from evaluation.metrics import associate, ate, frame_pairs, rpe, time_pairs, umeyama_sim3
from tests.helpers import trajectory_cases

CASES = trajectory_cases()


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
