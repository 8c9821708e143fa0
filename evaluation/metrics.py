"""Trajectory error metrics: ATE after a Sim(3) Umeyama alignment, as the paper reports it.

Positions are (N, 3) arrays in mm, already associated row by row.
"""

from __future__ import annotations

import dataclasses

import numpy as np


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
