"""``bronchovo eval``: score an estimated trajectory against a reference, as the paper does.

The inputs are read and associated by :func:`load`, the figures are :func:`score`'s. Why a fused
state is scored with the VO's orientation: docs/decisions.md, "The fused state carries the VO's
orientation".
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from evaluation.metrics import associate, ate, frame_pairs, rpe, time_pairs
from shared.errors import BronchovoError
from shared.messages import FusedState, Stream, TruthPose, decode
from shared.trajectory import Trajectory, read_tum

ESTIMATES = ("state", "vo")


class EvalError(BronchovoError):
    """Inputs that cannot be scored (too few poses in common, a missing stream)."""


@dataclasses.dataclass(frozen=True)
class Associated:
    t_s: np.ndarray  # (N,) reference times
    T_est: np.ndarray  # (N, 4, 4)
    T_ref: np.ndarray
    n_est: int  # poses before association
    n_ref: int


def trajectories_from_mcap(path: str | Path, estimate: str = "state") -> tuple[dict, dict]:
    """``{seq: (t_s, T)}`` of the estimate stream and of the truth stream of a recording.

    Orientation of a fused state: the observer's forward axis has no roll (the
    paper's psi = 0), so the state carries ``R_world_cam``: the VO's orientation
    while it tracks, and its last one while it does not, as the VO holds it
    (``services/observer/measurements.py``). RPE rotation scores that, so the fused RPE
    is the VO's own.
    """
    from shared.recording import iter_recorded

    if estimate not in ESTIMATES:
        raise EvalError(f"--estimate {estimate!r}: one of {', '.join(ESTIMATES)}")
    wanted = Stream(estimate)
    est: dict[int, tuple[float, np.ndarray]] = {}
    ref: dict[int, tuple[float, np.ndarray]] = {}
    for _key, stream, payload, _log, _pub in iter_recorded(path):
        if stream is wanted:
            m = decode(stream, payload)
            T = m.T_world_cam() if isinstance(m, FusedState) else m.T_world_cam
            est[m.seq] = (m.stamp_ns / 1e9, T)
        elif stream is Stream.TRUTH:
            m: TruthPose = decode(stream, payload)
            ref[m.seq] = (m.stamp_ns / 1e9, m.T_world_cam)
    if not est:
        raise EvalError(f"{path}: no {estimate} messages")
    if not ref:
        raise EvalError(f"{path}: no truth messages to score against")
    return est, ref


def associate_by_seq(est: dict, ref: dict) -> Associated:
    seqs = sorted(set(est) & set(ref))
    if len(seqs) < 3:
        raise EvalError(f"only {len(seqs)} frames have both an estimate and a reference")
    return Associated(
        np.array([ref[s][0] for s in seqs]),
        np.stack([est[s][1] for s in seqs]),
        np.stack([ref[s][1] for s in seqs]),
        len(est),
        len(ref),
    )


def associate_by_time(est: Trajectory, ref: Trajectory, max_diff_s: float) -> Associated:
    i, j = associate(est.t_s, ref.t_s, max_diff_s)
    if len(i) < 3:
        raise EvalError(f"only {len(i)} poses associate within {max_diff_s} s")
    return Associated(ref.t_s[j], est.T_world_cam[i], ref.T_world_cam[j], len(est), len(ref))


def load(
    est: str | None = None,
    ref: str | None = None,
    mcap: str | None = None,
    estimate: str = "state",
    max_diff_s: float = 0.02,
) -> Associated:
    """The estimate and the reference, associated.

    Inputs are two TUM files (associated by timestamp within a tolerance), or an
    MCAP recording, where the estimate is the `state` (fused) or `vo` stream and
    the reference the `truth` stream (associated exactly, by frame seq).
    """
    if mcap is not None:
        if est or ref:
            raise EvalError("give either --mcap or --est and --ref, not both")
        return associate_by_seq(*trajectories_from_mcap(mcap, estimate))
    if not (est and ref):
        raise EvalError("give --est and --ref (TUM files), or --mcap")
    return associate_by_time(read_tum(est), read_tum(ref), max_diff_s)


def score(a: Associated, delta_frames: int | None = 10, delta_s: float | None = None) -> dict:
    """Every figure of one estimate against its reference (JSON-ready).

    ATE: positions after the Sim(3) Umeyama alignment, RMSE/mean/median/max in mm.
    RPE: over a delta in frames (default 10, the paper's table) or in seconds, on
    consecutive non-overlapping pairs (as evo does); rotation error in degrees,
    translation error in mm after scaling the estimate by the alignment's scale.
    """
    result = ate(a.T_est[:, :3, 3], a.T_ref[:, :3, 3])
    pairs = time_pairs(a.t_s, delta_s) if delta_s is not None else frame_pairs(len(a.t_s), delta_frames)
    relative = rpe(a.T_est, a.T_ref, pairs, scale=result.scale)
    return {
        "poses": {"associated": len(a.t_s), "estimate": a.n_est, "reference": a.n_ref},
        "ate_mm": {
            "rmse": result.rmse_mm,
            "mean": result.mean_mm,
            "median": result.median_mm,
            "max": result.max_mm,
        },
        "sim3_scale": result.scale,
        "rpe": {
            "delta": {"frames": delta_frames} if delta_s is None else {"s": delta_s},
            **relative.summary(),
        },
        "duration_s": float(a.t_s[-1] - a.t_s[0]),
        "path_length_mm": float(np.linalg.norm(np.diff(a.T_ref[:, :3, 3], axis=0), axis=1).sum()),
    }


def plot(path: str | Path, a: Associated, title: str = "") -> None:
    """Trajectory against truth (3D, top, side) after Sim(3) alignment, and the error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from evaluation.metrics import umeyama_sim3

    est = umeyama_sim3(a.T_est[:, :3, 3], a.T_ref[:, :3, 3]).apply(a.T_est[:, :3, 3])
    ref = a.T_ref[:, :3, 3]
    error = np.linalg.norm(est - ref, axis=1)
    fig = plt.figure(figsize=(16, 4.2))
    ax = fig.add_subplot(1, 4, 1, projection="3d")
    ax.plot(*ref.T, "k", lw=2, label="truth")
    ax.plot(*est.T, "C3", lw=1, label="estimate")
    ax.set(title="3D", xlabel="x mm", ylabel="y mm", zlabel="z mm")
    ax.legend(fontsize=7)
    for k, (i, j, name) in enumerate(((0, 1, "top (x-y)"), (0, 2, "side (x-z)")), start=2):
        ax = fig.add_subplot(1, 4, k)
        ax.plot(ref[:, i], ref[:, j], "k", lw=2)
        ax.plot(est[:, i], est[:, j], "C3", lw=1)
        ax.set(title=name, xlabel="xyz"[i] + " mm", ylabel="xyz"[j] + " mm", aspect="equal")
    ax = fig.add_subplot(1, 4, 4)
    ax.plot(a.t_s - a.t_s[0], error, "C3")
    ax.set(title=f"position error, ATE {math.sqrt(np.mean(error**2)):.1f} mm", xlabel="t s", ylabel="mm")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_scores(name: str, s: dict) -> str:
    a, r = s["ate_mm"], s["rpe"]
    rot, trans = r.get("rotation_deg_rmse", math.nan), r.get("translation_mm_rmse", math.nan)
    return (
        f"{name}: {s['poses']['associated']} poses over {s['duration_s']:.1f} s "
        f"({s['path_length_mm']:.0f} mm); ATE rmse {a['rmse']:.2f} mm (mean {a['mean']:.2f}, "
        f"median {a['median']:.2f}, max {a['max']:.2f}), Sim(3) scale {s['sim3_scale']:.3f}; "
        f"RPE ({r['pairs']} pairs) rotation rmse {rot:.2f} deg, translation rmse {trans:.2f} mm"
    )


def main(args) -> int:
    a = load(args.est, args.ref, args.mcap, args.estimate, args.max_diff)
    scores = score(a, args.delta, args.delta_s)
    name = args.estimate if args.mcap else Path(args.est).name
    print(format_scores(name, scores))
    if args.json:
        Path(args.json).write_text(json.dumps(scores, indent=1))
        print(f"figures: {args.json}")
    if args.plot:
        plot(args.plot, a, f"{name} against the reference")
        print(f"plots: {args.plot}")
    return 0
