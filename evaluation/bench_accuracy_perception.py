"""Accuracy of the perception stages on simulator seeds nothing was trained on.

``bronchovo bench depth``: the depth U-Net against the photometric fallback on
test seeds, AbsRel, RMSE and delta < 1.25, metric and median-scaled.

``bronchovo bench heading``: the vanishing-point heading's angle to the true
airway direction (the axis of the branch the tip is in, in the camera frame),
over fly-throughs on evaluation seeds, for three pipelines: ours (detector,
SORT, depth U-Net), with photometric depth instead, and an oracle that feeds
the paper's heading the simulator's own lumen boxes and depth, which isolates
the error of the method from that of perception. The optical axis itself,
taken as the heading, is the baseline every pipeline must beat.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.depth.heading import vanishing_heading
from services.depth.network import depth_metrics, load_depth_net, predict_depth_mm
from services.depth.photometric import photometric_depth_mm
from services.detector.model import DetectorParams, LumenDetector
from services.detector.sort import SortTracker
from shared.paths import models_dir
from sim.simulation import SimConfig, Simulation

MODELS = models_dir()


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "mean": float(a.mean()),
    }


def bench_depth(seeds: list[int], duration_s: float, every: int, json_path: str | None) -> int:
    net = load_depth_net(MODELS / "depth_unet.pt", threads=2)
    rows: dict[str, list[dict]] = {
        "network_metric": [],
        "network_median_scaled": [],
        "photometric_median_scaled": [],
    }
    for seed in seeds:
        sim = Simulation(SimConfig(seed=seed, duration_s=duration_s, randomize=True))
        for frame in sim.frames(step=every):
            pred = predict_depth_mm(net, frame.image_bgr)
            rows["network_metric"].append(depth_metrics(pred, frame.depth_mm, median_scaled=False))
            rows["network_median_scaled"].append(depth_metrics(pred, frame.depth_mm, median_scaled=True))
            photo = photometric_depth_mm(frame.image_bgr)
            rows["photometric_median_scaled"].append(depth_metrics(photo, frame.depth_mm, median_scaled=True))
    result = {
        k: {m: float(np.mean([r[m] for r in v])) for m in v[0]} | {"frames": len(v)} for k, v in rows.items()
    }
    print(f"bench depth: seeds {seeds} (held out), randomised appearance, every {every}th frame")
    print(f"{'':<28}{'AbsRel':>8}{'RMSE mm':>10}{'d<1.25':>8}")
    for name, m in result.items():
        print(f"{name:<28}{m['abs_rel']:>8.3f}{m['rmse_mm']:>10.2f}{m['delta_1_25']:>8.3f}")
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2))
    return 0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def bench_heading(seeds: list[int], duration_s: float, json_path: str | None) -> int:
    detector = LumenDetector(MODELS / "lumen_yolov8n.onnx", params=DetectorParams(threads=2))
    net = load_depth_net(MODELS / "depth_unet.pt", threads=2)
    # "optical_axis" is no estimate at all (d = [0, 0, 1]): the bar any heading must clear.
    errors: dict[str, list[float]] = {"ours": [], "photometric_depth": [], "oracle": [], "optical_axis": []}
    frames_total = 0
    for seed in seeds:
        sim = Simulation(SimConfig(seed=seed, duration_s=duration_s))
        tracker = SortTracker()
        K = sim.intrinsics.K
        for frame in sim.frames():
            frames_total += 1
            R_world_cam = frame.T_airway_cam[:3, :3]
            d_true = R_world_cam.T @ sim.tree[frame.branch].direction
            det = detector.detect(frame.image_bgr)
            boxes = np.array([t.box_xyxy for t in tracker.update(det.boxes_xyxy, det.scores)]).reshape(-1, 4)
            variants = {
                "ours": (predict_depth_mm(net, frame.image_bgr), boxes),
                "photometric_depth": (photometric_depth_mm(frame.image_bgr), boxes),
                "oracle": (frame.depth_mm, np.array([b.box_xyxy for b in frame.lumens]).reshape(-1, 4)),
            }
            errors["optical_axis"].append(_angle_deg(np.array([0.0, 0.0, 1.0]), d_true))
            for name, (depth, b) in variants.items():
                heading = vanishing_heading(depth, b, K)
                if heading.valid:
                    errors[name].append(_angle_deg(heading.d_cam, d_true))
    result = {
        name: _summary(e) | {"valid_fraction": len(e) / max(frames_total, 1)} for name, e in errors.items()
    }
    print(
        f"bench heading: seeds {seeds}, {duration_s:g} s each, {frames_total} frames; "
        f"error to the true airway direction, degrees"
    )
    print(f"{'pipeline':<20}{'median':>8}{'p90':>8}{'mean':>8}{'valid':>8}")
    for name, s in result.items():
        if s["n"]:
            print(
                f"{name:<20}{s['median']:>8.1f}{s['p90']:>8.1f}{s['mean']:>8.1f}{s['valid_fraction']:>8.2f}"
            )
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=2))
    return 0
