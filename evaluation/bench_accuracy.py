"""``bronchovo bench accuracy``: the paper's Table I on simulated airways.

K simulated fly-throughs go through the pipeline offline and each row is scored against the
truth; :func:`main` lists the rows and the scores, :func:`check_closures` the loop-closure checks.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from evaluation.offline import Branch, Perception
from evaluation.sequences import frame_message
from evaluation.trajectory_eval import associate_by_seq, plot, score
from shared.errors import BronchovoError
from shared.messages import FusedState, VoPose

FPS = 10.0  # the paper's rate
RPE_DELTA = 10  # frames, the RPE's delta

# Row name -> (VO flags, observer flags or None for the VO alone).
ROWS: dict[str, tuple[tuple[str, ...], tuple[str, ...] | None]] = {
    "orb": (("--backend", "orb"), None),
    "sift": (("--backend", "sift"), None),
    "flow": (("--backend", "flow"), None),
    "ours (paper gains)": (("--backend", "flow"), ("--gains", "paper")),
    "ours (tuned gains)": (("--backend", "flow"), ("--gains", "tuned")),
    "ours (drift gains)": (("--backend", "flow"), ("--gains", "drift")),
    "flow + loops": (("--backend", "flow", "--loops"), None),
    "ours (drift gains, loops)": (("--backend", "flow", "--loops"), ("--gains", "drift")),
}
BASELINES = ("orb", "sift", "flow")
FALSE_CLOSURE_MM = 10.0
REVISIT_MM = 5.0
REVISIT_DEG = 30.0


@dataclasses.dataclass
class SequenceRun:
    seed: int
    duration_s: float
    lobes: list[str]
    bifurcations: int
    estimates: dict[str, dict[int, tuple[float, np.ndarray]]]
    truth: dict[int, tuple[float, np.ndarray]]
    seconds: float
    loops: dict | None = None  # the loop closures, checked against the truth


def run_sequence(seed: int, duration_s: float, rows: dict = ROWS) -> SequenceRun:
    from sim.simulation import SimConfig, Simulation

    start = time.monotonic()
    sim = Simulation(SimConfig(seed=seed, duration_s=duration_s, fps=FPS, randomize=True))
    perception = Perception()
    # Rows that share a VO configuration share one VO instance (the same poses), as live they would.
    branches: dict[tuple[str, ...], Branch] = {}
    for name, (vo_flags, observer_flags) in rows.items():
        if vo_flags not in branches:
            branches[vo_flags] = Branch(vo_flags, {})
        if observer_flags is not None:
            branches[vo_flags].observers[name] = Branch.make_observer(observer_flags)
    vo_rows = {vo_flags: name for name, (vo_flags, observer_flags) in rows.items() if observer_flags is None}
    estimates: dict[str, dict] = {name: {} for name in rows}
    truth, branch_ids = {}, []

    def collect(vo_flags, tagged):
        for tag, m in tagged:
            if isinstance(m, FusedState):
                estimates[tag][m.seq] = (m.stamp_ns / 1e9, m.T_world_cam())
            elif isinstance(m, VoPose) and vo_flags in vo_rows:
                estimates[vo_rows[vo_flags]][m.seq] = (m.stamp_ns / 1e9, m.T_world_cam)

    for f in sim.frames():
        frame = frame_message(f, sim.intrinsics.K)
        truth[f.seq] = (f.t_s, f.T_world_cam)
        branch_ids.append(f.branch)
        _lumens, depth, heading = perception.process(frame)
        for vo_flags, branch in branches.items():
            collect(vo_flags, branch.process_tagged(frame, depth, heading))
    for vo_flags, branch in branches.items():
        collect(vo_flags, branch.finish())

    closers = [b.vo.loops for b in branches.values() if b.vo.loops is not None]
    loops = check_closures(closers[0], truth) if closers else None
    tree = sim.tree
    lobes = sorted({tree.branches[b].lobe for b in branch_ids if b >= 0} & set(tree.lobes()))
    deeper = sum(
        1
        for a, b in zip(branch_ids, branch_ids[1:], strict=False)
        if a >= 0 and b >= 0 and tree.branches[b].generation > tree.branches[a].generation
    )
    return SequenceRun(seed, duration_s, lobes, deeper, estimates, truth, time.monotonic() - start, loops)


def check_closures(closer, truth: dict[int, tuple[float, np.ndarray]]) -> dict:
    """The loop closer's places and closures against the truth: false closures, revisits closed.

    Each accepted closure is checked against the truth here, and only here: it is *false* when the
    two views' true camera centres lie more than ``FALSE_CLOSURE_MM`` apart. A place the loop closer
    made is a *revisit* when an older place (at least the closer's ``min_age_s`` before) truly lies
    within ``REVISIT_MM`` and looks the same way within ``REVISIT_DEG``; the share of revisits closed
    counts those that got a closure.
    """
    T = {seq: T_true for seq, (_, T_true) in truth.items()}
    errors, false = [], 0
    for c in closer.closures:
        T_old_new = np.linalg.inv(T[c.old_seq]) @ T[c.seq]
        false += np.linalg.norm(T[c.seq][:3, 3] - T[c.old_seq][:3, 3]) > FALSE_CLOSURE_MM
        errors.append(float(np.linalg.norm(T_old_new[:3, 3] - c.T_old_new[:3, 3])))
    closed = {c.seq for c in closer.closures}
    places = closer.places
    revisits = revisits_closed = 0
    for k, place in enumerate(places):
        here = T[place.seq]
        for old in places[:k]:
            if place.t_s - old.t_s < closer.config.min_age_s:
                break
            there = T[old.seq]
            near = np.linalg.norm(here[:3, 3] - there[:3, 3]) <= REVISIT_MM
            if near and np.degrees(np.arccos(np.clip(here[:3, 2] @ there[:3, 2], -1, 1))) <= REVISIT_DEG:
                revisits += 1
                revisits_closed += place.seq in closed
                break
    return {
        "places": len(places),
        "closures": len(closer.closures),
        "false_closures": int(false),
        "closure_error_mm_median": float(np.median(errors)) if errors else None,
        "revisits": revisits,
        "revisits_closed": revisits_closed,
    }


def _table(per_sequence: list[dict], names: list[str]) -> str:
    head = (
        "| seq (seed, s, lobes, bifurcations) | " + " | ".join(f"{n} ATE mm / RPE deg" for n in names) + " |"
    )
    lines = [head, "|" + " --- |" * (len(names) + 1)]
    for s in per_sequence:
        cells = [
            f"{s['scores'][n]['ate_mm']['rmse']:.1f} / {s['scores'][n]['rpe']['rotation_deg_rmse']:.1f}"
            for n in names
        ]
        lobes = f"{len(s['lobes'])} ({','.join(s['lobes'])})"
        label = f"{s['seed']}, {s['duration_s']:.0f} s, {lobes}, {s['bifurcations']}"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    means = [
        f"**{np.mean([s['scores'][n]['ate_mm']['rmse'] for s in per_sequence]):.1f} / "
        f"{np.mean([s['scores'][n]['rpe']['rotation_deg_rmse'] for s in per_sequence]):.1f}**"
        for n in names
    ]
    lines.append("| **mean** | " + " | ".join(means) + " |")
    return "\n".join(lines)


def main(seeds: list[int], durations: list[float], out_dir: str, json_path: str | None) -> int:
    """The table: every row of :data:`ROWS` on each seed, per sequence and on average.

    K simulated fly-throughs (evaluation seeds, never trained on; randomised
    appearance; the operator visits leaves of several lobes, with pauses,
    retractions, tremor and wall approaches) go through the pipeline offline: the
    services' own pure cores, built from their default flags (see
    ``evaluation/offline.py``), fed in the order a live run produces. Rows: each
    VO backend alone (default parameters; its own reset on a loss, as the paper
    gives its baselines), and ours: the observer on the flow VO with the heading
    and the looming cue, with the paper's gains, the observer study's tuned preset
    and the drift preset (tuned on seeds 100 and 101, which are not used here).
    Two more rows close loops on revisits (the VO's ``--loops``,
    ``services/vo/loops.py``): the flow VO alone with its pose-graph correction,
    and ours (drift gains) on top of it (:func:`check_closures` checks each accepted closure).
    Scores: ATE after Sim(3) (mm) and RPE over 10 frames (deg), per sequence and
    on average. The truth is read only to score.
    """
    if len(durations) == 1:
        durations = durations * len(seeds)
    if len(durations) != len(seeds):
        raise BronchovoError(f"{len(seeds)} seeds but {len(durations)} durations")
    shortest = min(durations)
    if round(shortest * FPS) <= RPE_DELTA:  # the fly-through's frame count, as sim/trajectory.py rounds it
        raise BronchovoError(
            f"--durations {shortest:g}: a sequence needs more than {RPE_DELTA} frames at {FPS:g} fps "
            f"(over {RPE_DELTA / FPS:g} s) for one RPE pair"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(ROWS)
    per_sequence = []
    for seed, duration in zip(seeds, durations, strict=True):
        run = run_sequence(seed, duration)
        scores = {n: score(associate_by_seq(run.estimates[n], run.truth), RPE_DELTA) for n in names}
        per_sequence.append(
            {
                "seed": seed,
                "duration_s": duration,
                "lobes": run.lobes,
                "bifurcations": run.bifurcations,
                "seconds_to_run": run.seconds,
                "scores": scores,
                "loops": run.loops,
            }
        )
        ours = associate_by_seq(run.estimates["ours (drift gains)"], run.truth)
        plot(out / f"seq{seed}_ours_drift.png", ours, f"seed {seed}: ours (drift gains) against the truth")
        plot(
            out / f"seq{seed}_flow.png",
            associate_by_seq(run.estimates["flow"], run.truth),
            f"seed {seed}: flow VO",
        )
        print(
            f"seed {seed} ({duration:g} s, lobes {run.lobes}, {run.bifurcations} bifurcations, "
            f"{run.seconds:.0f} s to run): "
            + ", ".join(
                f"{n} {scores[n]['ate_mm']['rmse']:.1f} mm / {scores[n]['rpe']['rotation_deg_rmse']:.1f} deg"
                for n in names
            ),
            flush=True,
        )
        if run.loops is not None:
            print(f"  loops: {run.loops}", flush=True)
    table = _table(per_sequence, names)
    means = {n: float(np.mean([s["scores"][n]["ate_mm"]["rmse"] for s in per_sequence])) for n in names}
    best_baseline = min(BASELINES, key=lambda n: means[n])
    rpe_means = {
        n: float(np.mean([s["scores"][n]["rpe"]["rotation_deg_rmse"] for s in per_sequence])) for n in names
    }
    lowest_rpe = min(names, key=lambda n: rpe_means[n])
    verdict = [
        f"{n}: ATE {means[n] / means[best_baseline] - 1:+.0%} against the best baseline ({best_baseline}); "
        "the paper claims better than -50 %"
        for n in names
        if n not in BASELINES
    ]
    verdict.append(f"lowest RPE: {lowest_rpe} ({rpe_means[lowest_rpe]:.1f} deg); the paper claims ours")
    loops = [s["loops"] for s in per_sequence if s["loops"] is not None]
    if loops:
        keys = ("closures", "false_closures", "revisits", "revisits_closed")
        total = {k: sum(lp[k] for lp in loops) for k in keys}
        verdict.append(
            f"loop closures: {total['closures']}, of which false (true views > {FALSE_CLOSURE_MM:g} mm "
            f"apart) {total['false_closures']}; revisits closed {total['revisits_closed']} "
            f"of {total['revisits']}"
        )
    text = f"# bench accuracy: the paper's Table I on simulated airways\n\n{table}\n\n" + "\n".join(
        f"- {v}" for v in verdict
    )
    (out / "table.md").write_text(text + "\n")
    print("\n" + text)
    result = {
        "rows": names,
        "per_sequence": per_sequence,
        "mean_ate_mm": means,
        "best_baseline": best_baseline,
    }
    (out / "accuracy.json").write_text(json.dumps(result, indent=1))
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=1))
    print(f"\ntable: {out / 'table.md'}, figures: {out / 'accuracy.json'}, plots: {out}/seq*.png")
    return 0
