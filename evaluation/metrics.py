"""Trajectory error metrics: ATE after a Sim(3) Umeyama alignment, as the paper reports it.

Positions are (N, 3) arrays in mm, already associated row by row.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.geometry import rotation_angle


@dataclasses.dataclass(frozen=True)
class Sim3:
    scale: float
    R: np.ndarray  # 3x3
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * points @ self.R.T + self.t


def umeyama_sim3(est_xyz: np.ndarray, ref_xyz: np.ndarray, with_scale: bool = True) -> Sim3:
    """The similarity that best maps ``est`` onto ``ref`` in least squares (Umeyama 1991)."""
    est, ref = np.asarray(est_xyz, np.float64), np.asarray(ref_xyz, np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3 or len(est) < 3:
        raise ValueError(f"need two (N>=3, 3) position arrays, got {est.shape} and {ref.shape}")
    mu_e, mu_r = est.mean(0), ref.mean(0)
    e, r = est - mu_e, ref - mu_r
    U, S, Vt = np.linalg.svd(r.T @ e / len(est))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_e = float(np.mean(np.sum(e**2, axis=1)))
    scale = float(np.trace(np.diag(S) @ D) / var_e) if with_scale and var_e > 0 else 1.0
    return Sim3(scale, R, mu_r - scale * R @ mu_e)


@dataclasses.dataclass(frozen=True)
class AteResult:
    rmse_mm: float
    mean_mm: float
    median_mm: float
    max_mm: float
    scale: float  # of the alignment: how far the estimate's own scale was off
    errors_mm: np.ndarray  # (N,)


def ate(est_xyz: np.ndarray, ref_xyz: np.ndarray, with_scale: bool = True) -> AteResult:
    """Absolute trajectory error after Sim(3) (or SE(3), ``with_scale=False``) alignment."""
    alignment = umeyama_sim3(est_xyz, ref_xyz, with_scale)
    errors = np.linalg.norm(alignment.apply(np.asarray(est_xyz, np.float64)) - ref_xyz, axis=1)
    return AteResult(
        float(np.sqrt(np.mean(errors**2))),
        float(errors.mean()),
        float(np.median(errors)),
        float(errors.max()),
        alignment.scale,
        errors,
    )


@dataclasses.dataclass(frozen=True)
class RpeResult:
    rotation_deg: np.ndarray  # per pair, the angle of the relative rotation error
    translation_mm: np.ndarray  # per pair, |translation error| after scaling the estimate
    pairs: list[tuple[int, int]]
    scale: float  # applied to the estimate's translations first

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {"pairs": len(self.pairs), "scale": self.scale}
        for name, values in (("rotation_deg", self.rotation_deg), ("translation_mm", self.translation_mm)):
            if values.size:
                out[f"{name}_rmse"] = float(np.sqrt(np.mean(values**2)))
                out[f"{name}_mean"] = float(values.mean())
                out[f"{name}_median"] = float(np.median(values))
                out[f"{name}_max"] = float(values.max())
        return out


def frame_pairs(n: int, delta: int) -> list[tuple[int, int]]:
    """Consecutive, non-overlapping pairs ``(i, i + delta)`` (what evo's RPE uses by default)."""
    if delta < 1:
        raise ValueError("delta must be at least 1 frame")
    ids = np.arange(0, n, delta)
    return [(int(i), int(j)) for i, j in zip(ids, ids[1:], strict=False)]


def time_pairs(t_s: np.ndarray, delta_s: float) -> list[tuple[int, int]]:
    """Consecutive pairs whose second pose is the first one at least ``delta_s`` later."""
    if delta_s <= 0:
        raise ValueError("delta must be positive")
    pairs, i = [], 0
    while True:
        j = int(np.searchsorted(t_s, t_s[i] + delta_s - 1e-9))
        if j >= len(t_s):
            return pairs
        pairs.append((i, j))
        i = j


def rpe(T_est: np.ndarray, T_ref: np.ndarray, pairs: list[tuple[int, int]], scale: float = 1.0) -> RpeResult:
    """Relative pose error over ``pairs``: E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) (TUM RGB-D's notation).

    ``scale`` multiplies the estimate's translations first, so a monocular
    trajectory is compared at the reference's scale (the Sim(3) alignment's).
    The rotation part needs no alignment: it is invariant to it.
    """
    P = np.array(T_est, dtype=np.float64, copy=True)
    P[:, :3, 3] *= scale
    Q = np.asarray(T_ref, dtype=np.float64)
    rot, trans = [], []
    for i, j in pairs:
        ref_rel = np.linalg.inv(Q[i]) @ Q[j]
        est_rel = np.linalg.inv(P[i]) @ P[j]
        E = np.linalg.inv(ref_rel) @ est_rel
        rot.append(np.degrees(rotation_angle(E[:3, :3])))
        trans.append(np.linalg.norm(E[:3, 3]))
    return RpeResult(np.array(rot), np.array(trans), list(pairs), scale)


def associate(t_est: np.ndarray, t_ref: np.ndarray, max_diff_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of the nearest reference time to each estimate time within ``max_diff_s``.

    Each reference pose is used at most once (the closest estimate keeps it),
    and the pairs come out in time order.
    """
    t_est, t_ref = np.asarray(t_est, np.float64), np.asarray(t_ref, np.float64)
    if not len(t_est) or not len(t_ref):
        return np.zeros(0, int), np.zeros(0, int)
    right = np.clip(np.searchsorted(t_ref, t_est), 1, len(t_ref) - 1)
    left = right - 1
    nearest = np.where(np.abs(t_ref[left] - t_est) <= np.abs(t_ref[right] - t_est), left, right)
    if len(t_ref) == 1:
        nearest = np.zeros(len(t_est), int)
    diff = np.abs(t_ref[nearest] - t_est)
    best: dict[int, int] = {}
    for i in np.flatnonzero(diff <= max_diff_s):
        j = int(nearest[i])
        if j not in best or diff[i] < diff[best[j]]:
            best[j] = int(i)
    est_idx = np.array(sorted(best.values()), int)
    ref_idx = nearest[est_idx].astype(int)
    return est_idx, ref_idx
