"""``bronchovo bench observer``: the paper's observer study, its update cost, and the tuned variant."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from evaluation.observer_study import (
    StudyConfig,
    draw_panels,
    make_trajectories,
    run_observer,
    tune,
    update_cost_us,
)
from services.observer.estimator import PRESETS

READINGS = {
    "rotation, sigma_p per axis (default)": {},
    "rotation, sigma_p as 3D RMS": {"sigma_p_axis": "norm"},
    "path turn 10-50 deg, sigma_p per axis": {"heading_model": "path"},
    "path turn 10-50 deg, sigma_p as 3D RMS": {"heading_model": "path", "sigma_p_axis": "norm"},
}


def _summary(results) -> dict:
    settling = np.array([r.settling_s for r in results])
    settled = np.array([r.settled_rmse_mm for r in results])
    return {
        "mean_rmse_mm": float(np.mean([r.rmse_mm for r in results])),
        "max_rmse_mm": float(np.max([r.rmse_mm for r in results])),
        "mean_settled_rmse_mm": float(np.nanmean(settled)) if np.isfinite(settled).any() else math.nan,
        "mean_settling_s": float(np.nanmean(settling)) if np.isfinite(settling).any() else math.nan,
        "n_settled": int(np.isfinite(settling).sum()),
        "n": len(results),
    }


def main(png: str | None, run_tuning: bool, json_path: str | None) -> int:
    config = StudyConfig()
    trajectories = make_trajectories(config)
    presets = dict(PRESETS)
    if run_tuning:
        tuned, tuning_rmse = tune(config)
        print(f"grid search on the tuning seeds: best mean RMSE {tuning_rmse:.2f} mm with {tuned}")
        presets["searched"] = tuned
    out: dict = {"config": dataclasses.asdict(config), "presets": {}, "readings": {}}

    print(
        f"\nobserver study: {config.n_trajectories} trajectories, dt {config.dt_s * 1e3:.0f} ms, "
        f"{config.speed_mm_s:g} mm/s, sigma_p {config.sigma_p_mm:g} mm per axis, "
        f"heading rotated {config.heading_rotation_deg[0]:g}-{config.heading_rotation_deg[1]:g} deg, "
        f"settled = 0.5 s mean error below {config.settle_mm:g} mm"
    )
    per_preset = {}
    for name, gains in presets.items():
        results = [run_observer(t, gains, config) for t in trajectories]
        per_preset[name] = results
        out["presets"][name] = {
            "gains": dataclasses.asdict(gains),
            "trajectories": [
                {
                    "rmse_mm": r.rmse_mm,
                    "settled_rmse_mm": r.settled_rmse_mm,
                    "settling_s": r.settling_s,
                    "measurement_rmse_mm": r.measurement_rmse_mm,
                    "final_kappa_hat": float(r.kappa_hat[-1]),
                    "kappa": t.kappa,
                }
                for r, t in zip(results, trajectories, strict=True)
            ],
            **_summary(results),
        }

    header = f"{'traj':>4} {'R mm':>5} {'turn':>5} {'kappa':>5} {'p_m RMSE':>8}"
    for name in presets:
        header += f" | {name + ' RMSE':>13} {'settle s':>8} {'k_hat':>5}"
    print(header)
    for i, traj in enumerate(trajectories):
        row = (
            f"{i + 1:>4} {traj.arc_radius_mm:5.1f} {traj.turn_deg:5.0f} {traj.kappa:5.2f} "
            f"{per_preset['paper'][i].measurement_rmse_mm:8.1f}"
        )
        for name in presets:
            r = per_preset[name][i]
            row += f" | {r.rmse_mm:13.1f} {r.settling_s:8.2f} {r.kappa_hat[-1]:5.2f}"
        print(row)
    for name in presets:
        s = out["presets"][name]
        print(
            f"{name:>8}: mean RMSE {s['mean_rmse_mm']:.1f} mm (max {s['max_rmse_mm']:.1f}), after settling "
            f"{s['mean_settled_rmse_mm']:.1f} mm, settles in {s['mean_settling_s']:.2f} s "
            f"({s['n_settled']}/{s['n']} settle)"
        )

    print("\nthe paper's open choices, read each way (mean RMSE mm over the same 10 draws):")
    for label, change in READINGS.items():
        reading = dataclasses.replace(config, **change)
        trajs = make_trajectories(reading)
        row = {name: _summary([run_observer(t, g, reading) for t in trajs]) for name, g in presets.items()}
        out["readings"][label] = row
        print(f"  {label:<40} " + "  ".join(f"{n} {s['mean_rmse_mm']:5.1f}" for n, s in row.items()))

    out["update_cost_us"] = {name: update_cost_us(gains=g) for name, g in presets.items()}
    print(
        "\nupdate cost (CPython, all three measurements): "
        + ", ".join(f"{n} {us:.1f} us/step" for n, us in out["update_cost_us"].items())
    )
    if png:
        draw_panels(png, trajectories, per_preset["paper"], config, "observer study, the paper's gains")
        tuned_png = png.replace(".png", "_tuned.png") if png.endswith(".png") else png + "_tuned.png"
        draw_panels(tuned_png, trajectories, per_preset["tuned"], config, "observer study, tuned gains")
        print(f"panels: {png}, {tuned_png}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=1)
    return 0
