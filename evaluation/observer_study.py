"""The paper's simulation study of the observer (its Fig. "observer triad"), as a benchmark.

The paper leaves several things open; every choice is a field of :class:`StudyConfig`, so the
study is one config (docs/decisions.md, "Observer study: the paper's open points as config fields").
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from services.observer.estimator import HighGainObserver, ObserverGains
from shared.geometry import orthonormal_frame, unit

# Seeds of the trajectories that report figures, and the disjoint ones that tune.
REPORT_SEED = 2026
TUNING_SEED = 7


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """The whole study as one config: the trajectories, the measurements and every open point.

    Ten trajectories, each a straight segment from the origin followed by a
    tangent circular arc of radius 10-20 mm, sampled at dt = 50 ms at constant
    speed; the observer sees an i.i.d. Gaussian position trace (sigma_p = 20 mm),
    a corrupted heading and a noisy scaled speed cue with an unknown kappa. The
    paper leaves several things open; each choice is a field here:

    - ``sigma_p`` is per axis (so the 3D noise has an RMS of sqrt(3) * 20 mm);
      ``sigma_p_axis="norm"`` reads it as the RMS of the 3D noise instead.
    - "random heading rotations (typ. 10-50 deg)" has two readings. ``heading_model
      = "rotation"`` (default): each heading sample is the true direction rotated
      by an angle drawn uniformly from 10-50 deg about a random axis perpendicular
      to it, i.i.d. per sample; the arc then bends by 45-90 deg. ``"path"``: the
      arc itself turns the heading by 10-50 deg and the heading samples carry a
      small Gaussian error (``heading_sigma_deg``). The study reports both.
    - speed 10 mm/s, straight part 30-50 mm, speed cue ``v_tilde = kappa v +
      N(0, sigma_v)`` with kappa drawn from 0.5-2.
    - How the observer starts: :func:`run_observer`.
    """

    n_trajectories: int = 10
    dt_s: float = 0.05
    speed_mm_s: float = 10.0
    straight_mm: tuple[float, float] = (30.0, 50.0)
    arc_radius_mm: tuple[float, float] = (10.0, 20.0)
    sigma_p_mm: float = 20.0
    sigma_p_axis: Literal["per_axis", "norm"] = "per_axis"
    heading_model: Literal["rotation", "path"] = "rotation"
    heading_rotation_deg: tuple[float, float] = (10.0, 50.0)
    arc_angle_deg: tuple[float, float] = (45.0, 90.0)  # the arc's turn under the "rotation" reading
    heading_sigma_deg: float = 3.0  # heading noise under the "path" reading
    kappa: tuple[float, float] = (0.5, 2.0)
    sigma_v: float = 1.0  # speed-cue noise, cue units (kappa * mm/s)
    settle_mm: float = 10.0  # settled once the 0.5 s running mean error stays below this
    seed: int = REPORT_SEED


@dataclasses.dataclass(frozen=True)
class StudyTrajectory:
    t_s: np.ndarray  # (N,)
    p_true: np.ndarray  # (N, 3) mm
    d_true: np.ndarray  # (N, 3) unit
    p_m: np.ndarray
    d_m: np.ndarray
    v_tilde: np.ndarray  # (N,)
    kappa: float
    arc_radius_mm: float
    turn_deg: float


def make_trajectory(config: StudyConfig, rng: np.random.Generator) -> StudyTrajectory:
    """A straight segment along world x from the origin, then a tangent arc in a random plane."""
    straight = rng.uniform(*config.straight_mm)
    radius = rng.uniform(*config.arc_radius_mm)
    turn_range = config.heading_rotation_deg if config.heading_model == "path" else config.arc_angle_deg
    turn = math.radians(rng.uniform(*turn_range))
    bend_azimuth = rng.uniform(0, 2 * math.pi)
    x = np.array([1.0, 0.0, 0.0])
    normal = np.array([0.0, math.cos(bend_azimuth), math.sin(bend_azimuth)])  # towards the arc's centre
    length = straight + radius * turn
    s = np.arange(0.0, length, config.speed_mm_s * config.dt_s)
    on_arc = s > straight
    angle = np.where(on_arc, (s - straight) / radius, 0.0)
    p = np.where(
        on_arc[:, None],
        straight * x + radius * (np.sin(angle)[:, None] * x + (1 - np.cos(angle))[:, None] * normal),
        s[:, None] * x,
    )
    d = np.cos(angle)[:, None] * x + np.sin(angle)[:, None] * normal
    n = len(s)

    sigma = config.sigma_p_mm / (math.sqrt(3) if config.sigma_p_axis == "norm" else 1.0)
    p_m = p + rng.normal(0.0, sigma, (n, 3))
    d_m = np.empty_like(d)
    for i in range(n):
        e1, e2 = orthonormal_frame(d[i])
        a = rng.uniform(0, 2 * math.pi)
        axis = math.cos(a) * e1 + math.sin(a) * e2
        if config.heading_model == "rotation":
            err = math.radians(rng.uniform(*config.heading_rotation_deg))
        else:
            err = abs(rng.normal(0.0, math.radians(config.heading_sigma_deg)))
        d_m[i] = unit(Rotation.from_rotvec(axis * err).apply(d[i]))
    kappa = rng.uniform(*config.kappa)
    v_tilde = kappa * config.speed_mm_s + rng.normal(0.0, config.sigma_v, n)
    return StudyTrajectory(s / config.speed_mm_s, p, d, p_m, d_m, v_tilde, kappa, radius, math.degrees(turn))


def make_trajectories(config: StudyConfig) -> list[StudyTrajectory]:
    rng = np.random.default_rng(config.seed)
    return [make_trajectory(config, rng) for _ in range(config.n_trajectories)]


@dataclasses.dataclass(frozen=True)
class RunResult:
    p_hat: np.ndarray  # (N, 3)
    d_hat: np.ndarray
    kappa_hat: np.ndarray
    error_mm: np.ndarray  # (N,) |p_hat - p|
    rmse_mm: float
    settled_rmse_mm: float  # after the settling time (nan when it never settles)
    settling_s: float  # nan when it never settles
    measurement_rmse_mm: float  # of p_m itself, for scale


def settling_time(t_s: np.ndarray, error_mm: np.ndarray, threshold_mm: float, window_s: float = 0.5) -> float:
    """First time after which the running mean error over ``window_s`` stays below ``threshold_mm``."""
    n = max(1, int(round(window_s / (t_s[1] - t_s[0])))) if len(t_s) > 1 else 1
    running = np.convolve(error_mm, np.ones(n) / n, mode="full")[: len(error_mm)]
    above = np.flatnonzero(running >= threshold_mm)
    if not above.size:
        return float(t_s[0])
    if above[-1] == len(t_s) - 1:
        return math.nan
    return float(t_s[above[-1] + 1])


def run_observer(traj: StudyTrajectory, gains: ObserverGains, config: StudyConfig) -> RunResult:
    """One observer run on one study trajectory, its errors against the truth.

    The observer starts at the origin (the paths' common start, the paper's
    entry point), takes its angles from the first heading sample, with
    v_hat = 0 and kappa_hat = 1; it never sees the truth.
    """
    obs = HighGainObserver(gains=gains, dt=config.dt_s)
    n = len(traj.t_s)
    p_hat, d_hat, kappa_hat = np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
    for i in range(n):
        s = obs.update(traj.t_s[i], p_m=traj.p_m[i], d_m=traj.d_m[i], v_tilde=traj.v_tilde[i])
        p_hat[i], d_hat[i], kappa_hat[i] = s.p, s.direction, s.kappa
    error = np.linalg.norm(p_hat - traj.p_true, axis=1)
    settle = settling_time(traj.t_s, error, config.settle_mm)
    after = error[traj.t_s >= settle] if math.isfinite(settle) else np.array([])
    return RunResult(
        p_hat,
        d_hat,
        kappa_hat,
        error,
        float(np.sqrt(np.mean(error**2))),
        float(np.sqrt(np.mean(after**2))) if after.size else math.nan,
        settle,
        float(np.sqrt(np.mean(np.sum((traj.p_m - traj.p_true) ** 2, axis=1)))),
    )


def mean_rmse(trajectories: list[StudyTrajectory], gains: ObserverGains, config: StudyConfig) -> float:
    return float(np.mean([run_observer(t, gains, config).rmse_mm for t in trajectories]))


# The grid the tuned preset was chosen from; kept small so `--tune` runs in seconds.
TUNING_GRID = {
    "alpha_p": (0.25, 0.5, 1.0, 2.0),
    "k_par": (0.35, 1.0, 2.0, 4.0),
    "alpha_v": (0.1, 0.25, 0.5, 1.0),
    "alpha_o": (2.0, 5.0, 15.0),
    "error_lpf_tau_s": (0.05, 0.2),
    "orientation_law": ("gradient", "geodesic"),
}


def tune(config: StudyConfig, base: ObserverGains | None = None) -> tuple[ObserverGains, float]:
    """Grid search on trajectories drawn from TUNING_SEED (never the reported ones); the best gains."""
    base = base or ObserverGains()
    trajectories = make_trajectories(dataclasses.replace(config, seed=TUNING_SEED))
    best, best_rmse = base, math.inf
    names = list(TUNING_GRID)
    for values in itertools.product(*(TUNING_GRID[k] for k in names)):
        gains = dataclasses.replace(base, **dict(zip(names, values, strict=True)))
        rmse = mean_rmse(trajectories, gains, config)
        if rmse < best_rmse:
            best, best_rmse = gains, rmse
    return best, best_rmse


def update_cost_us(n_steps: int = 20000, gains: ObserverGains | None = None) -> float:
    """Mean wall time of one ``update`` with all three measurements present, in microseconds."""
    rng = np.random.default_rng(0)
    p_m = [tuple(x) for x in rng.normal(0, 20, (256, 3))]
    d_m = [tuple(unit(x)) for x in rng.normal(0, 0.2, (256, 3)) + [1, 0, 0]]
    v = list(rng.normal(10, 1, 256))
    obs = HighGainObserver(gains=gains)
    start = time.perf_counter()
    for i in range(n_steps):
        j = i & 255
        obs.update(i * 0.05, p_m=p_m[j], d_m=d_m[j], v_tilde=v[j])
    return (time.perf_counter() - start) / n_steps * 1e6


def draw_panels(
    path: str, trajectories: list[StudyTrajectory], results: list[RunResult], config: StudyConfig, title: str
) -> None:
    """The paper's three panels: 3D paths, estimate vs truth, error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = range(min(5, len(trajectories)))
    fig = plt.figure(figsize=(15, 4.8))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    for i in shown:
        (line,) = ax3.plot(*trajectories[i].p_true.T, lw=2)
        ax3.plot(*results[i].p_hat.T, "--", color=line.get_color(), lw=1)
    ax3.set(title="(a) truth (solid) and estimate (dashed)", xlabel="x mm", ylabel="y mm", zlabel="z mm")

    ax = fig.add_subplot(1, 3, 2)
    traj, res = trajectories[0], results[0]
    for k, name in enumerate("xyz"):
        ax.plot(traj.t_s, traj.p_m[:, k], ".", ms=2, alpha=0.3, color=f"C{k}")
        ax.plot(traj.t_s, traj.p_true[:, k], color=f"C{k}", lw=2, label=f"{name} truth")
        ax.plot(traj.t_s, res.p_hat[:, k], "--", color="k", lw=1)
    ax.set(title="(b) trajectory 1: truth, estimate (--), p_m (dots)", xlabel="t s", ylabel="mm")
    ax.legend(fontsize=7)

    ax = fig.add_subplot(1, 3, 3)
    for i in shown:
        ax.plot(
            trajectories[i].t_s, results[i].error_mm, lw=1, label=f"traj {i + 1}: {results[i].rmse_mm:.1f}"
        )
    ax.axhline(config.settle_mm, color="grey", ls=":", lw=1)
    ax.set(title="(c) |p_hat - p| (legend: RMSE mm)", xlabel="t s", ylabel="mm")
    ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
