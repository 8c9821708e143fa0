"""``bronchovo export``: trained weights as the ONNX models the services run on the CPU.

``export detector`` writes the float ONNX of a YOLOv8 checkpoint and, with ``--int8``, its int8
quantisation, calibrated on frames of simulator training trees or on a folder of your own frames.
``export depth`` writes the depth U-Net's ONNX. Both print how far the export is from the
checkpoint on the calibration frames, so that a bad export is seen before it is shipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shared.errors import ConfigError
from sim.seeds import TRAIN, parse_seeds

CALIBRATION_SEEDS = "1000-1015"  # training trees, randomised as trained on; half with the clinical artefacts
CALIBRATION_FRAMES_PER_SEED = 6


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="trained weights as ONNX (and int8) models for the CPU")
    verbs = p.add_subparsers(dest="export_verb", required=True)
    det = verbs.add_parser("detector", help="a YOLOv8 checkpoint as float ONNX, and optionally int8")
    det.add_argument("--weights", required=True, help="the ultralytics checkpoint (.pt)")
    det.add_argument("--out", required=True, help="the float ONNX to write")
    det.add_argument("--int8", default=None, metavar="FILE", help="also write its int8 quantisation here")
    det.add_argument("--imgsz", type=int, default=256, help="the network's input size")
    _add_calibration(det)
    dep = verbs.add_parser("depth", help="the depth U-Net checkpoint as ONNX")
    dep.add_argument("--weights", required=True, help="the checkpoint (.pt)")
    dep.add_argument("--out", required=True, help="the ONNX to write")
    _add_calibration(dep)


def _add_calibration(p) -> None:
    p.add_argument(
        "--calibration-seeds",
        default=CALIBRATION_SEEDS,
        help=f"training trees whose frames calibrate and check the export (default {CALIBRATION_SEEDS})",
    )
    p.add_argument(
        "--calibration-images",
        default=None,
        metavar="DIR",
        help="a folder of your own frames to use instead of rendered ones",
    )


def calibration_frames(seeds_text: str, images_dir: str | None) -> list[np.ndarray]:
    """BGR frames: the folder's images, or frames spread over fly-throughs of training trees."""
    if images_dir:
        import cv2

        from shared.image_files import image_files

        return [cv2.imread(str(p)) for p in image_files(images_dir)]
    from sim.simulation import SimConfig, Simulation

    seeds = parse_seeds(seeds_text)
    if not seeds or not all(s in TRAIN for s in seeds):
        raise ConfigError(
            f"--calibration-seeds {seeds_text}: use training trees ({TRAIN.start}-{TRAIN.stop - 1})"
        )
    duration_s, fps = 36.0, 1.0
    frames = []
    for i, seed in enumerate(seeds):
        config = SimConfig(seed=seed, duration_s=duration_s, fps=fps, randomize=True, artefacts=bool(i % 2))
        sim = Simulation(config)
        step = max(1, int(duration_s * fps) // CALIBRATION_FRAMES_PER_SEED)
        frames += [f.image_bgr for f in sim.frames(step=step)][:CALIBRATION_FRAMES_PER_SEED]
    return frames


def run(args) -> int:
    weights = Path(args.weights)
    if not weights.is_file():
        raise ConfigError(f"--weights {weights}: no such file")
    frames = calibration_frames(args.calibration_seeds, args.calibration_images)
    report = (
        _export_detector(args, weights, frames)
        if args.export_verb == "detector"
        else _export_depth(args, weights, frames)
    )
    print(json.dumps(report, indent=2))
    return 0


def _export_detector(args, weights: Path, frames: list[np.ndarray]) -> dict:
    from services.detector.model import DetectorParams, LumenDetector
    from services.detector.quantize import quantize_detector
    from services.detector.training import export_onnx

    out = export_onnx(weights, args.out, args.imgsz)
    report = {"onnx": str(out)}
    if args.int8:
        quantize_detector(out, args.int8, frames, args.imgsz)
        params = DetectorParams(imgsz=args.imgsz)
        report["int8"] = str(args.int8)
        report["int8_against_float"] = detection_agreement(
            LumenDetector(out, params=params), LumenDetector(args.int8, params=params), frames
        )
    return report


def detection_agreement(reference, candidate, frames: list[np.ndarray], min_iou: float = 0.5) -> dict:
    """How many of the reference's boxes the candidate finds again (IoU >= ``min_iou``), and how
    many boxes it adds: the float model is the reference for its quantisation."""
    from services.detector.sort import iou_matrix

    found = reference_boxes = candidate_boxes = 0
    for image in frames:
        a, b = reference.detect(image).boxes_xyxy, candidate.detect(image).boxes_xyxy
        reference_boxes += len(a)
        candidate_boxes += len(b)
        if len(a) and len(b):
            found += int((iou_matrix(a, b).max(axis=1) >= min_iou).sum())
    return {
        "frames": len(frames),
        "reference_boxes": reference_boxes,
        "candidate_boxes": candidate_boxes,
        "found_again": found / reference_boxes if reference_boxes else 1.0,
    }


def _export_depth(args, weights: Path, frames: list[np.ndarray]) -> dict:
    from services.depth.inference import load_depth_estimator
    from services.depth.network import export_depth_onnx

    out = export_depth_onnx(weights, args.out)
    torch_estimate, onnx_estimate = load_depth_estimator(weights), load_depth_estimator(out)
    rel = [float(np.max(np.abs(onnx_estimate(f) / torch_estimate(f) - 1))) for f in frames]
    return {"onnx": str(out), "frames": len(frames), "max_relative_difference": max(rel, default=0.0)}
