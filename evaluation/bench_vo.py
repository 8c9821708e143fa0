"""``bronchovo bench vo``: each VO backend's speed and accuracy, and how well each looming cue
tracks the true insertion speed, on simulated fly-throughs (evaluation seeds, never trained on).

Frames are JPEG, as the source publishes them; depth maps are the shipped
depth network's, delivered one frame late as in the live pipeline. The truth is
read only to score.
"""

from __future__ import annotations

import json

import numpy as np
from scipy.stats import pearsonr

from evaluation.metrics import ate
from evaluation.sequences import SimSequence, forward_speed, render_sequence
from services.vo.core import VoCore
from services.vo.features import BACKENDS
from services.vo.looming import LoomingConfig
from services.vo.odometry import VoConfig
from shared.messages import TrackingState

CUES = ("rho_dot_median", "rho_rate_median", "speed_mm_s")


def replay(seq: SimSequence, core: VoCore, depth_lag: int = 1):
    """Feed a sequence through a VoCore as the service would; the poses and looming messages."""
    poses, looming = [], {}
    for i, frame in enumerate(seq.frames):
        j = i - depth_lag
        if seq.depth is not None and j >= 0:
            core.update_depth(seq.depth[j])
        pose, cue = core.update_frame(frame)
        poses.append(pose)
        if cue is not None:
            looming[frame.seq] = cue
    return poses, looming


def _collect_cues(samples: dict, label: str, seq: SimSequence, looming: dict, v_true: np.ndarray) -> None:
    for cue in CUES:
        pairs = samples.setdefault(f"{cue} ({label})", [])
        for i, frame in enumerate(seq.frames):
            msg = looming.get(frame.seq)
            value = getattr(msg, cue) if msg is not None and msg.valid else None
            if value is not None and np.isfinite(v_true[i]):
                pairs.append((v_true[i], value))


def main(
    seeds: list[int], duration_s: float, fps: float, json_path: str | None, look: str | None = None
) -> int:
    rows: dict[str, list[dict]] = {b: [] for b in BACKENDS}
    cue_samples: dict[str, list[tuple[float, float]]] = {}
    for seed in seeds:
        seq = render_sequence(seed, duration_s, fps, look=look)
        v_true = forward_speed(seq.t_s, seq.T_world_cam_true)
        truth_xyz = seq.T_world_cam_true[:, :3, 3]
        for backend in BACKENDS:
            core = VoCore(VoConfig(backend=backend))
            poses, looming = replay(seq, core)
            if backend == "flow":
                _collect_cues(cue_samples, "rotation from depth", seq, looming, v_true)
            est = np.array([p.T_world_cam[:3, 3] for p in poses])
            result = ate(est, truth_xyz)
            n = len(poses)
            rows[backend].append(
                {
                    "seed": seed,
                    "frames": n,
                    "ate_sim3_mm": result.rmse_mm,
                    "alignment_scale": result.scale,
                    "tracking_fraction": sum(p.state is TrackingState.TRACKING for p in poses) / n,
                    "losses": core.counters.losses,
                    "vo_ms": core.counters.vo_s / n * 1e3,
                    "looming_ms": core.counters.looming_s / n * 1e3,
                    "truth_path_mm": float(np.linalg.norm(np.diff(truth_xyz, axis=0), axis=1).sum()),
                }
            )
        for rotation in ("vo", "none"):
            core = VoCore(VoConfig(backend="flow"), LoomingConfig(rotation=rotation))
            _, looming = replay(seq, core)
            label = "rotation from flow VO" if rotation == "vo" else "rotation not removed"
            _collect_cues(cue_samples, label, seq, looming, v_true)

    print(
        f"bench vo: seeds {seeds}, {duration_s:g} s at {fps:g} fps, 256x256 JPEG, "
        f"{'the ' + look + ' look' if look else 'randomised looks'}, depth network one frame late"
    )
    print(
        f"{'backend':>8} {'seed':>4} {'ATE mm':>7} {'scale':>6} {'tracked':>7} {'losses':>6} "
        f"{'VO ms':>6} {'VO fps':>6}"
    )
    summary = {}
    for backend, rs in rows.items():
        for r in rs:
            print(
                f"{backend:>8} {r['seed']:>4} {r['ate_sim3_mm']:7.1f} {r['alignment_scale']:6.2f} "
                f"{r['tracking_fraction']:7.0%} {r['losses']:>6} {r['vo_ms']:6.1f} {1e3 / r['vo_ms']:6.0f}"
            )
        vo_ms = float(np.mean([r["vo_ms"] for r in rs]))
        summary[backend] = {
            "mean_ate_sim3_mm": float(np.mean([r["ate_sim3_mm"] for r in rs])),
            "mean_tracking_fraction": float(np.mean([r["tracking_fraction"] for r in rs])),
            "vo_ms": vo_ms,
            "vo_fps": 1e3 / vo_ms,
            "looming_ms": float(np.mean([r["looming_ms"] for r in rs])),
        }
        s = summary[backend]
        print(
            f"{backend:>8} mean ATE {s['mean_ate_sim3_mm']:.1f} mm, "
            f"tracked {s['mean_tracking_fraction']:.0%}, "
            f"VO {s['vo_fps']:.0f} fps ({s['vo_ms']:.1f} ms), looming {s['looming_ms']:.1f} ms per frame"
        )
    truth_spread = {r["seed"]: r["truth_path_mm"] for r in rows[BACKENDS[0]]}
    print(f"   truth path lengths (mm): {truth_spread}")

    print("\nlooming cue against the true forward speed v_z (pooled over seeds):")
    cues = {}
    for name, pairs in cue_samples.items():
        a = np.array(pairs)
        if len(a) < 3:
            cues[name] = {"n": len(a)}
            continue
        r = float(pearsonr(a[:, 0], a[:, 1])[0])
        slope = float(np.polyfit(a[:, 0], a[:, 1], 1)[0])
        cues[name] = {"pearson_r": r, "slope_per_mm_s": slope, "n": len(a)}
        print(f"  {name:<44} r = {r:5.2f}  slope {slope:8.3f} per mm/s  (n={len(a)})")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"per_sequence": rows, "summary": summary, "looming": cues}, f, indent=1)
    return 0
