import numpy as np
import pytest

from shared.camera import Intrinsics, resolve_intrinsics
from shared.errors import ConfigError
from shared.trajectory import (
    Trajectory,
    pose_from_xyz_quat_xyzw,
    read_tum,
    write_tum,
    xyz_quat_xyzw_from_pose,
)
from tests.helpers import random_pose


def test_pose_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = random_pose(rng)
        assert np.allclose(pose_from_xyz_quat_xyzw(*xyz_quat_xyzw_from_pose(T)), T)


def test_tum_file_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    traj = Trajectory(np.arange(5) * 0.1, np.stack([random_pose(rng) for _ in range(5)]))
    write_tum(tmp_path / "t.tum", traj)
    back = read_tum(tmp_path / "t.tum")
    assert np.allclose(back.t_s, traj.t_s) and np.allclose(back.T_world_cam, traj.T_world_cam, atol=1e-6)


def test_interpolation_is_exact_at_samples_and_linear_between():
    rng = np.random.default_rng(3)
    poses = np.stack([random_pose(rng) for _ in range(3)])
    traj = Trajectory(np.array([0.0, 1.0, 2.0]), poses)
    assert np.allclose(traj.at(1.0), poses[1])
    mid = traj.at(0.5)
    assert np.allclose(mid[:3, 3], (poses[0, :3, 3] + poses[1, :3, 3]) / 2)
    assert np.allclose(mid[:3, :3].T @ mid[:3, :3], np.eye(3))
    assert traj.at(-0.1) is None and traj.at(2.1) is None


def test_csv_with_header_is_read_and_bad_files_name_the_path(tmp_path):
    path = tmp_path / "em.csv"
    path.write_text("t,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,2,2,3,0,0,0,1\n")
    assert len(read_tum(path)) == 2
    path.write_text("0,1,2,3,0,0,0,1\n1,2,x,3,0,0,0,1\n")
    with pytest.raises(ConfigError, match="em.csv:2"):
        read_tum(path)
    with pytest.raises(ConfigError, match="missing.tum"):
        read_tum(tmp_path / "missing.tum")


def test_intrinsics_scale_and_load(tmp_path):
    intr = Intrinsics(480, 480, 450, 450, 239.5, 239.5)
    small = intr.scaled_to(240, 240)
    assert small.fx == 225 and small.cx == pytest.approx(119.5)
    (tmp_path / "k.json").write_text(
        '{"width": 480, "height": 480, "fx": 450, "fy": 450, "cx": 239.5, "cy": 239.5}'
    )
    assert resolve_intrinsics(str(tmp_path / "k.json"), 240, 240) == small
    with pytest.raises(ConfigError, match="nope.json"):
        Intrinsics.load(tmp_path / "nope.json")
