"""``bronchovo bench perception``: per-frame latency and memory of each perception stage, on one core.

Frames come from a simulated fly-through on an evaluation seed. Each stage
runs alone with one thread, after a warm-up: the detector (torch and
onnxruntime, the same network and post-processing), SORT, the depth U-Net,
the photometric depth and the heading.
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
from services.depth.network import load_depth_net, predict_depth_mm
from services.depth.photometric import photometric_depth_mm
from services.detector.model import DetectorParams, LumenDetector
from services.detector.sort import SortTracker
from shared.paths import models_dir
from sim.simulation import SimConfig, Simulation

MODELS = models_dir()
TARGET_MS = {"detector": 25.0, "depth": 25.0}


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
    for backend, path in (("torch", MODELS / "lumen_yolov8n.pt"), ("onnx", MODELS / "lumen_yolov8n.onnx")):
        detector = LumenDetector(path, backend, DetectorParams(threads=1))
        out[f"detector_{backend}"] = _time_ms(detector.detect, images) | {"rss_delta_mb": _rss_mb() - rss0}
    detections = [detector.detect(im) for im in images]
    tracker = SortTracker()
    out["sort"] = _time_ms(lambda d: tracker.update(d.boxes_xyxy, d.scores, d.classes), detections)
    rss1 = _rss_mb()
    net = load_depth_net(MODELS / "depth_unet.pt", threads=1)
    out["depth_network"] = _time_ms(lambda im: predict_depth_mm(net, im), images) | {
        "rss_delta_mb": _rss_mb() - rss1
    }
    out["depth_photometric"] = _time_ms(photometric_depth_mm, images)
    depths = [predict_depth_mm(net, im) for im in images]
    pairs = list(zip(depths, detections, strict=True))
    out["heading"] = _time_ms(lambda p: vanishing_heading(p[0], p[1].boxes_xyxy, K), pairs)
    return out


def main(sizes: list[tuple[int, int]], n_frames: int, seed: int, json_path: str | None) -> int:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    results = [measure(w, h, n_frames, seed) for w, h in sizes]
    stages = ("detector_torch", "detector_onnx", "sort", "depth_network", "depth_photometric", "heading")
    print(f"bench perception: one core, one thread, {n_frames} frames of sim seed {seed}")
    print(f"{'stage':<18}" + "".join(f"{r['width']}x{r['height']} p50/p95 ms".rjust(26) for r in results))
    for stage in stages:
        cells = "".join(f"{r[stage]['p50_ms']:>12.2f} / {r[stage]['p95_ms']:<11.2f}" for r in results)
        print(f"{stage:<18}{cells}")
    first = results[0]
    for stage in ("detector_torch", "detector_onnx", "depth_network"):
        print(f"memory {stage}: +{first[stage]['rss_delta_mb']:.0f} MB RSS")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB")
    at256 = next((r for r in results if (r["width"], r["height"]) == (256, 256)), None)
    if at256:
        best = min(at256["detector_torch"]["p50_ms"], at256["detector_onnx"]["p50_ms"])
        faster = "onnx" if at256["detector_onnx"]["p50_ms"] <= at256["detector_torch"]["p50_ms"] else "torch"
        print(f"default detector backend by the numbers: {faster}")
        print(
            f"target detector <= {TARGET_MS['detector']:.0f} ms at 256: {'met' if best <= 25 else 'NOT met'} "
            f"({best:.1f} ms); depth <= {TARGET_MS['depth']:.0f} ms: "
            f"{'met' if at256['depth_network']['p50_ms'] <= 25 else 'NOT met'} "
            f"({at256['depth_network']['p50_ms']:.1f} ms)"
        )
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=2))
    return 0
