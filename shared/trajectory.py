"""Timed pose sequences: TUM files on disk, poses as 4x4 matrices in code, interpolation.

TUM lines are ``t tx ty tz qx qy qz qw`` (seconds, mm, scalar-last quaternion)
so that evo reads our files unchanged.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from shared.errors import ConfigError


def pose_from_xyz_quat_xyzw(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    T[:3, 3] = xyz
    return T


def xyz_quat_xyzw_from_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat()


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Poses ``T_world_cam`` (N x 4 x 4, mm) at strictly increasing times ``t_s`` (N, s)."""

    t_s: np.ndarray
    T_world_cam: np.ndarray

    def __post_init__(self) -> None:
        if self.t_s.ndim != 1 or self.T_world_cam.shape != (len(self.t_s), 4, 4):
            raise ValueError("need N times and N 4x4 poses")
        if len(self.t_s) > 1 and not np.all(np.diff(self.t_s) > 0):
            raise ValueError("times must increase strictly")

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def positions_xyz(self) -> np.ndarray:
        return self.T_world_cam[:, :3, 3]

    @classmethod
    def from_tum_array(cls, rows: np.ndarray) -> Trajectory:
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
        order = np.argsort(rows[:, 0], kind="stable")
        rows = rows[order]
        keep = np.concatenate([[True], np.diff(rows[:, 0]) > 0]) if len(rows) else np.zeros(0, bool)
        rows = rows[keep]
        T = np.tile(np.eye(4), (len(rows), 1, 1))
        if len(rows):
            T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
            T[:, :3, 3] = rows[:, 1:4]
        return cls(rows[:, 0].copy(), T)

    def to_tum_array(self) -> np.ndarray:
        if not len(self):
            return np.zeros((0, 8))
        quat_xyzw = Rotation.from_matrix(self.T_world_cam[:, :3, :3]).as_quat()
        return np.column_stack([self.t_s, self.positions_xyz, quat_xyzw])

    def at(self, t_s: float) -> np.ndarray | None:
        """The pose interpolated at ``t_s`` (linear in position, slerp in rotation), None outside."""
        if not len(self) or t_s < self.t_s[0] or t_s > self.t_s[-1]:
            return None
        i = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        if i >= len(self) - 1:
            return self.T_world_cam[-1].copy()
        t0, t1 = self.t_s[i], self.t_s[i + 1]
        a = (t_s - t0) / (t1 - t0)
        rotations = Rotation.from_matrix(self.T_world_cam[i : i + 2, :3, :3])
        T = np.eye(4)
        T[:3, :3] = Slerp([0.0, 1.0], rotations)(a).as_matrix()
        T[:3, 3] = (1 - a) * self.T_world_cam[i, :3, 3] + a * self.T_world_cam[i + 1, :3, 3]
        return T


def read_tum(path: str | Path) -> Trajectory:
    """A TUM file (space- or comma-separated, '#' comments, an optional header line)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"trajectory file not found: {path}") from None
    rows: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            if not rows and number == 1:
                continue  # a header line such as "t,x,y,z,qx,qy,qz,qw"
            raise ConfigError(f"{path}:{number}: not numbers: {line[:60]!r}") from None
        if len(values) != 8:
            raise ConfigError(f"{path}:{number}: expected 8 columns t x y z qx qy qz qw, got {len(values)}")
        rows.append(values)
    try:
        return Trajectory.from_tum_array(np.array(rows))
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    np.savetxt(path, trajectory.to_tum_array(), fmt="%.9f %.6f %.6f %.6f %.9f %.9f %.9f %.9f")
