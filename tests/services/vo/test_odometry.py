import numpy as np
import pytest

from evaluation.metrics import ate
from services.vo.core import VoCore
from services.vo.odometry import MonocularVO, VoConfig
from shared.messages import TrackingState


def _run(sim_run, backend, with_depth=True, frames=None):
    vo = MonocularVO(sim_run.frames[0].K, VoConfig(backend=backend))
    out = []
    for i in frames if frames is not None else range(len(sim_run.frames)):
        depth = sim_run.depth_mm[i - 1] if with_depth and i > 0 else None
        out.append(vo.update(sim_run.gray(i), depth))
    return vo, out


def _path_length(xyz):
    return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())


def test_flow_vo_tracks_in_millimetres_in_the_papers_world_frame(sim_run):
    vo, estimates = _run(sim_run, "flow")
    est = np.array([e.T_world_cam[:3, 3] for e in estimates])
    truth = sim_run.T_world_cam[:, :3, 3]
    tracked = np.mean([e.state is TrackingState.TRACKING for e in estimates])
    assert tracked > 0.9
    result = ate(est, truth)
    assert result.rmse_mm < 0.1 * _path_length(truth)
    assert 0.6 < result.scale < 1.6  # depth-scaled: about millimetres
    # No alignment at all: the VO world is the first camera's body frame, x forward, like the sim's.
    moved_est, moved_true = est[-1] - est[0], truth[-1] - truth[0]
    cos = moved_est @ moved_true / np.linalg.norm(moved_est) / np.linalg.norm(moved_true)
    assert cos > 0.9
    assert np.allclose(estimates[0].T_world_cam[:3, :3], sim_run.T_world_cam[0][:3, :3], atol=0.05)


def test_without_depth_the_shape_is_right_and_the_scale_is_the_vos_own(sim_run):
    _, estimates = _run(sim_run, "flow", with_depth=False)
    est = np.array([e.T_world_cam[:3, 3] for e in estimates])
    truth = sim_run.T_world_cam[:, :3, 3]
    assert ate(est, truth).rmse_mm < 0.15 * _path_length(truth)


@pytest.mark.parametrize("backend", ["orb", "sift"])
def test_descriptor_backends_track_part_of_the_way(sim_run, backend):
    _, estimates = _run(sim_run, backend)
    states = [e.state for e in estimates]
    assert TrackingState.TRACKING in states
    est = np.array([e.T_world_cam[:3, 3] for e in estimates])
    truth = sim_run.T_world_cam[:, :3, 3]
    assert ate(est, truth).rmse_mm < 0.2 * _path_length(truth)


def test_loss_is_declared_and_the_new_map_starts_at_the_last_good_pose(sim_run):
    vo = MonocularVO(sim_run.frames[0].K, VoConfig(backend="flow"))
    for i in range(30):
        vo.update(sim_run.gray(i), sim_run.depth_mm[i - 1] if i else None)
    before = vo.T_world_cam[:3, 3].copy()
    blank = np.zeros_like(sim_run.gray(0))
    lost = [vo.update(blank).state for _ in range(3)]
    assert TrackingState.LOST in lost and vo.n_losses >= 1
    after = [vo.update(sim_run.gray(i), sim_run.depth_mm[i - 1]) for i in range(33, 60)]
    assert after[-1].state is TrackingState.TRACKING
    assert vo.n_maps >= 2
    # The second map continues from where the first one ended, not from the origin.
    first_new = next(e for e in after if e.state is TrackingState.TRACKING)
    assert np.linalg.norm(first_new.T_world_cam[:3, 3] - before) < 10.0


def test_a_replay_gives_identical_poses(sim_run):
    def poses():
        core = VoCore(VoConfig(backend="orb"))
        out = []
        for i, frame in enumerate(sim_run.frames[:30]):
            if i:
                core.update_depth(sim_run.depth_message(i - 1))
            out.append(core.update_frame(frame)[0].T_world_cam)
        return np.array(out)

    assert np.array_equal(poses(), poses())


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(ValueError, match="orb, sift, flow"):
        VoConfig(backend="loftr")


@pytest.mark.parametrize("gain, expected_mm", [(1.0, 20.0), (0.3, 40.0 * 0.5**0.3), (0.0, 40.0)])
def test_a_keyframe_pulls_the_maps_scale_towards_the_depth_networks(gain, expected_mm):
    # A map at twice the depth map's distances (seen down long airways, where triangulating far
    # features lets the scale run away): the keyframe's rescale takes it ``gain`` of the way back.
    K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
    vo = MonocularVO(K, VoConfig(depth_scale_gain=gain))
    rng = np.random.default_rng(0)
    pixels = rng.uniform(20, 108, (50, 2))
    rays = np.c_[(pixels - 64) / 100.0, np.ones(50)]
    T_cam_world = np.linalg.inv(vo.T_world_cam)
    mapped_cam = rays * 40.0  # the map says 40 mm
    mapped = (mapped_cam - T_cam_world[:3, 3]) @ T_cam_world[:3, :3]  # into the world frame
    depth = np.full((128, 128), 20.0, np.float32)  # the network says 20 mm
    rescaled = vo._rescale_to_depth(mapped, pixels, depth)
    z = rescaled @ T_cam_world[2, :3] + T_cam_world[2, 3]
    assert np.median(z) == pytest.approx(expected_mm, rel=0.02)
