"""``bronchovo bench clinical``: the same fly-throughs as plain frames and through a video processor.

Each held-out simulated fly-through runs twice through the whole pipeline (:func:`run_seed`), and
both runs are scored against the simulator's truth (:func:`_score`); :func:`main` prints them
against the issue's targets.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from evaluation.metrics import ate
from evaluation.offline import OfflinePipeline
from evaluation.sequences import frame_message, stamp_ns_of
from services.detector.core import centres_inside
from services.detector.sort import iou_matrix
from services.source.core import FrameSource, FrameSourceConfig
from services.source.frame_prep import FramePrepConfig
from services.source.readers import CapturedImage
from shared.fov import fill_invalid
from shared.messages import Frame, Heading, Stream, VoPose
from sim.outputs import clinical_layout
from sim.simulation import SimConfig, Simulation

IOU_MATCH = 0.5


def add_arguments(p) -> None:
    p.add_argument("--seeds", default="0-2", help="evaluation seeds (never trained on)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of each fly-through")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--json", default=None, metavar="FILE")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _match(pred: np.ndarray, truth: np.ndarray) -> int:
    """Greedy one-to-one matches at IoU >= 0.5, best first."""
    if not len(pred) or not len(truth):
        return 0
    iou = iou_matrix(pred, truth)
    n = 0
    while iou.size and iou.max() >= IOU_MATCH:
        i, j = np.unravel_index(int(np.argmax(iou)), iou.shape)
        iou[i, :] = -1
        iou[:, j] = -1
        n += 1
    return n


class _Clock:
    """The source's capture clock, set to each simulated frame's time before it is captured."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


def _clinical_frames(sim: Simulation, config: SimConfig, sim_frames: list, tmp: Path):
    """The fly-through through a processor layout and the source's preparation: (frames, layout)."""
    layout = clinical_layout(config)
    calibration = tmp / f"intrinsics_{config.seed}.json"
    calibration.write_text(json.dumps(layout.intrinsics(sim.intrinsics).to_json()))
    clock = _Clock()
    source = FrameSource(
        FrameSourceConfig(str(calibration), prep=FramePrepConfig(fov="auto", deinterlace="auto")),
        clock_ns=clock,
    )
    processor = layout.processor()
    payloads = []
    prep_s = 0.0
    for f in sim_frames:
        image = processor.compose(f.image_bgr, f.t_s)
        clock.now_ns = stamp_ns_of(f.t_s)
        start = time.perf_counter()
        payloads += source.update(CapturedImage(image.shape[1], image.shape[0], f.t_s, image_bgr=image))
        prep_s += time.perf_counter() - start
    payloads += source.finish()
    frames = [Frame.from_msgpack(p) for s, p in payloads if s is Stream.FRAME]
    return frames, layout, prep_s


def _truth_boxes(f, layout, frame: Frame) -> np.ndarray:
    boxes = np.array([b.box_xyxy for b in f.lumens], np.float64).reshape(-1, 4)
    if layout is None:
        return boxes
    boxes = np.array([layout.transform_box(b) for b in boxes], np.float64).reshape(-1, 4)
    if frame.roi_xywh is not None:  # the published frame is the crop, scaled as a whole
        x, y, w, h = (float(v) for v in frame.roi_xywh)
        boxes = (boxes - np.array([x, y, x, y])) * np.array([frame.width / w, frame.height / h] * 2)
    return boxes


def _score(sim: Simulation, sim_frames: list, frames: list[Frame], layout, extra_s: float) -> dict:
    """One run scored against the simulator's truth, which the pipeline never reads:

    - the detector's recall and precision (its raw boxes on the published frame, less those off the
      valid pixels, as the detector service keeps them), IoU >= 0.5 against the simulator's lumen
      boxes mapped into the same frame; a lumen centred off the layout's view (a circle hides the
      square image's corners) is not in the clinical frame to be found, and is left out
      (``hidden_lumens`` says how many);
    - VO ATE after Sim(3) alignment (the VO has no metric scale);
    - the heading's angle to the true airway direction (the axis of the branch the tip is in);
    - the stages' frames per second on this machine (detector, depth, VO, observer in one process),
      and the source's preparation per frame (``source_prep_ms``: its own process in a live run).
    """
    pipeline = OfflinePipeline()
    detector = pipeline.perception.detector.detector
    tp = n_pred = n_truth = hidden = 0
    headings: list[float] = []
    vo_xyz, truth_xyz = [], []
    start = time.perf_counter()
    for f, frame in zip(sim_frames, frames, strict=True):
        mask = frame.valid_mask()
        det = detector.detect(fill_invalid(frame.image(), mask))  # what the detector service runs
        boxes = det.boxes_xyxy
        if mask is not None and len(boxes):
            boxes = boxes[centres_inside(boxes, mask)]
        truth = _truth_boxes(f, layout, frame)
        if mask is not None and len(truth):  # a lumen the layout hides (off its view) is not there
            visible = centres_inside(truth, mask)
            hidden += int((~visible).sum())
            truth = truth[visible]
        tp += _match(np.asarray(boxes, np.float64).reshape(-1, 4), truth)
        n_pred += len(boxes)
        n_truth += len(truth)
        for m in pipeline.process(frame):
            if isinstance(m, Heading) and m.valid:
                d_true = f.T_airway_cam[:3, :3].T @ sim.tree[f.branch].direction
                headings.append(_angle_deg(m.d_cam, d_true))
            elif isinstance(m, VoPose):
                vo_xyz.append(m.T_world_cam[:3, 3])
                truth_xyz.append(f.T_world_cam[:3, 3])
    run_s = time.perf_counter() - start
    vo_ate = ate(np.array(vo_xyz), np.array(truth_xyz), with_scale=True)
    return {
        "frames": len(frames),
        "recall": tp / max(n_truth, 1),
        "hidden_lumens": hidden / max(n_truth + hidden, 1),  # of the simulator's, off the view
        "precision": tp / max(n_pred, 1),
        "vo_ate_mm": vo_ate.rmse_mm,
        "heading_median_deg": float(np.median(headings)) if headings else math.nan,
        "heading_valid": len(headings) / max(len(frames), 1),
        "fps": len(frames) / run_s,
        # The source's own work per frame (its own process live, so not in the stages' fps).
        "source_prep_ms": 1000 * extra_s / max(len(frames), 1),
    }


def run_seed(seed: int, duration_s: float, fps: float, tmp: Path) -> dict:
    """One held-out fly-through, twice through the whole pipeline (the services' own
    cores, :mod:`evaluation.offline`), each run scored by :func:`_score`:

    - **plain**: the simulator's square frames with its exact intrinsics, as every figure so far;
    - **clinical**: the same frames composed into a processor's frame (:mod:`sim.clinical`: 720x576,
      720x480 or 1920x1080, a circle or an octagon on black, often off-centre, burnt-in text with a
      running clock, sometimes interlaced), then through the source's own preparation as a user's
      capture goes (``--fov auto``, ``--deinterlace auto``, overlays; :class:`FrameSource`), with the
      layout's intrinsics standing in for the user's calibration of the processor frame.

    The layouts are drawn per seed (the ``sim sequence --clinical`` draw), never seen in training.
    """
    config = SimConfig(seed=seed, duration_s=duration_s, fps=fps)
    sim = Simulation(config)
    sim_frames = list(sim.frames())
    plain = [frame_message(f, sim.intrinsics.K) for f in sim_frames]
    clinical, layout, prep_s = _clinical_frames(sim, config, sim_frames, tmp)
    roi = [int(v) for v in clinical[0].roi_xywh] if clinical[0].roi_xywh is not None else None
    return {
        "seed": seed,
        "layout": {
            "frame_size": list(layout.frame_size),
            "shape": layout.shape,
            "interlaced": layout.interlaced,
            "true_fov_xywh": list(layout.fov_bbox_xywh),
            "found_fov_xywh": roi,
        },
        "plain": _score(sim, sim_frames, plain, None, 0.0),
        "clinical": _score(sim, sim_frames, clinical, layout, prep_s),
    }


def _mean(rows: list[dict], name: str) -> dict:
    keys = rows[0][name].keys()
    return {k: float(np.nanmean([r[name][k] for r in rows])) for k in keys}


def main(seeds: list[int], duration_s: float, fps: float, json_path: str | None) -> int:
    """Every seed plain and clinical, the means, and clinical against plain.

    The targets (issue 13): recall and precision within 3 points of plain, VO ATE within 10 %, the
    heading's median within 1 degree, fps unchanged.
    """
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rows = [run_seed(s, duration_s, fps, Path(tmp)) for s in seeds]
    mean = {"plain": _mean(rows, "plain"), "clinical": _mean(rows, "clinical")}
    print(f"bench clinical: seeds {seeds}, {duration_s:g} s at {fps:g} fps; plain frames against the same")
    print("fly-through in a video processor's layout through the source's --fov auto (held-out layouts)")
    header = f"{'seed':<6}{'layout':<22}{'fov err px':>11}{'run':>10}{'recall':>8}{'prec':>7}"
    print(header + f"{'VO ATE mm':>11}{'head med':>10}{'fps':>7}{'prep ms':>9}")
    for r in rows:
        lay = r["layout"]
        found = lay["found_fov_xywh"]
        err = _box_error_px(found, lay["true_fov_xywh"]) if found else math.nan
        desc = (
            f"{lay['frame_size'][0]}x{lay['frame_size'][1]} {lay['shape']}{' i' if lay['interlaced'] else ''}"
        )
        for name in ("plain", "clinical"):
            s = r[name]
            print(
                f"{r['seed']:<6}{desc if name == 'clinical' else '':<22}"
                f"{'' if name == 'plain' else f'{err:.0f}':>11}{name:>10}"
                f"{s['recall']:>8.3f}{s['precision']:>7.3f}{s['vo_ate_mm']:>11.2f}"
                f"{s['heading_median_deg']:>10.2f}{s['fps']:>7.1f}{s['source_prep_ms']:>9.1f}"
            )
    for name in ("plain", "clinical"):
        m = mean[name]
        print(
            f"mean {name:>8}: recall {m['recall']:.3f} precision {m['precision']:.3f} "
            f"VO ATE {m['vo_ate_mm']:.2f} mm heading {m['heading_median_deg']:.2f} deg {m['fps']:.1f} fps"
        )
    p, c = mean["plain"], mean["clinical"]
    delta = {
        "recall_points": 100 * (c["recall"] - p["recall"]),
        "precision_points": 100 * (c["precision"] - p["precision"]),
        "vo_ate_ratio": c["vo_ate_mm"] / p["vo_ate_mm"] if p["vo_ate_mm"] > 0 else math.nan,
        "heading_median_deg": c["heading_median_deg"] - p["heading_median_deg"],
        "fps_ratio": c["fps"] / p["fps"] if p["fps"] > 0 else math.nan,
    }
    print(
        f"clinical - plain: recall {delta['recall_points']:+.1f} points, precision "
        f"{delta['precision_points']:+.1f} points (target within 3), "
        f"VO ATE x{delta['vo_ate_ratio']:.2f} (within 1.10), "
        f"heading {delta['heading_median_deg']:+.2f} deg (within 1), fps x{delta['fps_ratio']:.2f}"
    )
    if json_path:
        Path(json_path).write_text(json.dumps({"seeds": rows, "mean": mean, "delta": delta}, indent=2))
    return 0


def _box_error_px(a: list[int], b: list[int]) -> int:
    """The largest distance between the two boxes' corresponding edges, px."""
    ea = (a[0], a[1], a[0] + a[2], a[1] + a[3])
    eb = (b[0], b[1], b[0] + b[2], b[1] + b[3])
    return max(abs(u - v) for u, v in zip(ea, eb, strict=True))
