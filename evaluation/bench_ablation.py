"""``bronchovo bench ablation``: which input limits the fused estimate? Swap one for the truth at a time.

A diagnosis, not a result: the oracle rows are described at :func:`run`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from evaluation.offline import Branch, Perception
from evaluation.sequences import forward_speed, frame_message
from evaluation.trajectory_eval import associate_by_seq, score
from shared.messages import FusedState, Looming, VoPose

ORACLES = {
    "ours": (False, False),
    "ours + true heading": (True, False),
    "ours + true speed": (False, True),
    "ours + true heading and speed": (True, True),
}


def run(seed: int, duration_s: float, gains: str = "drift") -> dict:
    """One fly-through, every row of :data:`ORACLES`; the scores per row.

    The rows marked "true ..." feed the observer an oracle input built from the simulator's truth
    (benchmarks may read it, estimators never do), so the gap between a row and "ours" is what that
    stage's error costs:

    - true heading: d_cam = R_world_cam(VO)^T z_true, so d_world is the true
      camera axis, which the paper's model takes as the direction of travel;
    - true speed: the looming cue's speed_mm_s replaced by the true forward speed.

    It runs the same offline pipeline as ``bench accuracy`` (flow VO, the drift
    gains) on fly-throughs of its own seeds.
    """
    from sim.simulation import SimConfig, Simulation

    sim = Simulation(SimConfig(seed=seed, duration_s=duration_s, fps=10.0, randomize=True))
    perception = Perception()
    branch = Branch(("--backend", "flow"), {})
    observers = {name: Branch.make_observer(("--gains", gains)) for name in ORACLES}
    estimates = {name: {} for name in ["flow VO", *ORACLES]}
    truth = {}
    previous = None
    for f in sim.frames():
        frame = frame_message(f, sim.intrinsics.K)
        truth[f.seq] = (f.t_s, f.T_world_cam)
        _lumens, depth, heading = perception.process(frame)
        messages = branch.process(frame, depth, heading)
        pose = next(m for m in messages if isinstance(m, VoPose))
        looming = next((m for m in messages if isinstance(m, Looming)), None)
        estimates["flow VO"][pose.seq] = (f.t_s, pose.T_world_cam)
        v_true = 0.0
        if previous is not None:
            pair = forward_speed(np.array([previous[0], f.t_s]), np.stack([previous[1], f.T_world_cam]))
            v_true = float(pair[1])
        previous = (f.t_s, f.T_world_cam)
        for name, (true_heading, true_speed) in ORACLES.items():
            h, lo = heading, looming
            if true_heading:
                d_cam = pose.T_world_cam[:3, :3].T @ f.T_world_cam[:3, 2]
                h = dataclasses.replace(heading, valid=True, d_cam=d_cam / np.linalg.norm(d_cam))
            if true_speed and lo is not None:
                lo = dataclasses.replace(lo, valid=True, speed_mm_s=v_true)
            for m in (pose, h, lo):
                if m is None:
                    continue
                for s in observers[name].update(m):
                    estimates[name][s.seq] = (s.stamp_ns / 1e9, s.T_world_cam())
    for name, observer in observers.items():
        for s in observer.poll(float("inf")):
            if isinstance(s, FusedState):
                estimates[name][s.seq] = (s.stamp_ns / 1e9, s.T_world_cam())
    return {name: score(associate_by_seq(e, truth)) for name, e in estimates.items()}


def main(seeds: list[int], duration_s: float, json_path: str | None) -> int:
    rows = {}
    for seed in seeds:
        rows[seed] = run(seed, duration_s)
        print(
            f"seed {seed} ({duration_s:g} s): "
            + ", ".join(f"{n} {s['ate_mm']['rmse']:.1f} mm" for n, s in rows[seed].items()),
            flush=True,
        )
    names = list(next(iter(rows.values())))
    print(
        "\nmean ATE (mm): "
        + ", ".join(f"{n} {np.mean([rows[s][n]['ate_mm']['rmse'] for s in rows]):.1f}" for n in names)
    )
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1))
    return 0
