"""``bronchovo bench perception``: per-frame latency and memory of each perception stage, on one core.

Frames come from a simulated fly-through on an evaluation seed. Each stage
runs alone with one thread, after a warm-up: the detector (torch, onnxruntime
in float and in int8, the same network and post-processing), SORT, the depth
U-Net (torch and onnxruntime), the photometric depth and the heading.
"""

from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

import numpy as np
import psutil

from services.depth.heading import vanishing_heading
from services.depth.inference import load_depth_estimator
from services.depth.photometric import photometric_depth_mm
from services.detector.model import DetectorParams, LumenDetector
from services.detector.sort import SortTracker
from shared.paths import models_dir
from sim.simulation import SimConfig, Simulation

MODELS = models_dir()
TARGET_MS = {"detector": 25.0, "depth": 25.0}
# The same trained networks on each backend; the shipped defaults (shared.paths) last.
DETECTORS = {
    "detector_torch": MODELS / "lumen_yolov8n.pt",
    "detector_onnx": MODELS / "lumen_yolov8n.onnx",
    "detector_onnx_int8": MODELS / "lumen_yolov8n_int8.onnx",
}
DEPTH_NETWORKS = {"depth_torch": MODELS / "depth_unet.pt", "depth_onnx": MODELS / "depth_unet.onnx"}


def _time_ms(fn, inputs: list, warmup: int = 10) -> dict[str, float]:
    for x in inputs[:warmup]:
        fn(x)
    times = []
    for x in inputs:
        t0 = time.perf_counter()
        fn(x)
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "p50_ms": float(np.percentile(times, 50)),
        "p95_ms": float(np.percentile(times, 95)),
        "mean_ms": float(np.mean(times)),
    }


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 1e6


def measure(width: int, height: int, n_frames: int, seed: int) -> dict:
    sim = Simulation(SimConfig(seed=seed, duration_s=n_frames / 10 + 0.1, fps=10, width=width, height=height))
    frames = list(sim.frames())[:n_frames]
    images = [f.image_bgr for f in frames]
    K = sim.intrinsics.K
    out: dict = {"width": width, "height": height, "frames": len(images)}
    rss0 = _rss_mb()
    for stage, path in DETECTORS.items():
        detector = LumenDetector(path, params=DetectorParams(threads=1))
        out[stage] = _time_ms(detector.detect, images) | {"rss_delta_mb": _rss_mb() - rss0}
    detections = [detector.detect(im) for im in images]  # the shipped default's, listed last
    tracker = SortTracker()
    out["sort"] = _time_ms(lambda d: tracker.update(d.boxes_xyxy, d.scores, d.classes), detections)
    for stage, path in DEPTH_NETWORKS.items():
        rss1 = _rss_mb()
        estimate = load_depth_estimator(path, threads=1)
        out[stage] = _time_ms(estimate, images) | {"rss_delta_mb": _rss_mb() - rss1}
    out["depth_photometric"] = _time_ms(photometric_depth_mm, images)
    depths = [estimate(im) for im in images]
    pairs = list(zip(depths, detections, strict=True))
    out["heading"] = _time_ms(lambda p: vanishing_heading(p[0], p[1].boxes_xyxy, K), pairs)
    return out


def main(sizes: list[tuple[int, int]], n_frames: int, seed: int, json_path: str | None) -> int:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    results = [measure(w, h, n_frames, seed) for w, h in sizes]
    stages = (*DETECTORS, "sort", *DEPTH_NETWORKS, "depth_photometric", "heading")
    print(f"bench perception: one core, one thread, {n_frames} frames of sim seed {seed}")
    print(f"{'stage':<20}" + "".join(f"{r['width']}x{r['height']} p50/p95 ms".rjust(26) for r in results))
    for stage in stages:
        cells = "".join(f"{r[stage]['p50_ms']:>12.2f} / {r[stage]['p95_ms']:<11.2f}" for r in results)
        print(f"{stage:<20}{cells}")
    first = results[0]
    for stage in (*DETECTORS, *DEPTH_NETWORKS):
        print(f"memory {stage}: +{first[stage]['rss_delta_mb']:.0f} MB RSS")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB")
    at256 = next((r for r in results if (r["width"], r["height"]) == (256, 256)), None)
    if at256:
        for what, rows in (("detector", DETECTORS), ("depth", DEPTH_NETWORKS)):
            fastest = min(rows, key=lambda stage: at256[stage]["p50_ms"])
            ms, target = at256[fastest]["p50_ms"], TARGET_MS[what]
            print(
                f"fastest {what}: {fastest}, {ms:.1f} ms p50 at 256; target <= {target:.0f} ms: "
                f"{'met' if ms <= target else 'NOT met'}"
            )
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return 0
