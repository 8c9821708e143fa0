"""Frames and angles of the paper's kinematic model, as small pure functions.

The paper's body frame B has x forward; its tip direction is
``d(phi, theta) = [cos th, sin th cos ph, sin th sin ph]`` and ``R_world_body =
Rx(phi) @ Rz(theta)`` (its eq. for R_B^O; yaw psi = 0). The camera frame is
OpenCV's, z forward, x right, y down; ``R_BODY_CAM`` fixes how the two sit on
the tip: camera z is body x, camera x is body y, camera y is body z.
"""

from __future__ import annotations

import numpy as np

# Columns are the camera axes written in body coordinates.
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def forward_axis(phi: float, theta: float) -> np.ndarray:
    """The paper's unit forward axis d(phi, theta), in the world frame."""
    return np.array([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)])


def forward_axis_jacobian(phi: float, theta: float) -> np.ndarray:
    """J = d d / d [phi, theta], 3x2 (the paper's eq. for J)."""
    s_th, c_th, s_ph, c_ph = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    return np.array([[0.0, -s_th], [-s_th * s_ph, c_th * c_ph], [s_th * c_ph, c_th * s_ph]])


def angles_from_axis(d: np.ndarray) -> tuple[float, float]:
    """(phi, theta) of a unit direction: theta = arccos d_x, phi = atan2(d_z, d_y) (the paper's init)."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d)
    return float(np.arctan2(d[2], d[1])), float(np.arccos(np.clip(d[0], -1.0, 1.0)))


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def R_world_body(phi: float, theta: float) -> np.ndarray:
    """The paper's R_B^O = Rx(phi) Rz(theta); its first column is forward_axis(phi, theta)."""
    return rot_x(phi) @ rot_z(theta)


def T_world_cam_from_state(p_world: np.ndarray, phi: float, theta: float) -> np.ndarray:
    """The camera pose of a tip at p with angles (phi, theta), psi = 0."""
    T = np.eye(4)
    T[:3, :3] = R_world_body(phi, theta) @ R_BODY_CAM
    T[:3, 3] = p_world
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad) of the rotation R, from its trace (clipped, so rounding never leaves acos' domain)."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float64) / np.linalg.norm(v)


def orthonormal_frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that complete ``axis`` to a right-handed orthonormal frame."""
    axis = unit(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = unit(np.cross(helper, axis))
    return e1, np.cross(axis, e1)
