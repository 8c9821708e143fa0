"""Lumen detection with trained YOLOv8 weights, on torch or onnxruntime, with one shared post-processing.

Both backends run the raw network on the same pre-processed tensor and share
the decoding (YOLOv8's head gives, per anchor, a box as centre/size in input
pixels and one score per class) and the NMS, so their outputs and timings
compare like for like. ``--weights`` takes an ultralytics ``.pt`` checkpoint
or an ``.onnx`` export of one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from shared.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class DetectorParams:
    imgsz: int = 256
    conf: float = 0.25
    iou: float = 0.5  # NMS overlap
    max_det: int = 16
    threads: int = 1


@dataclasses.dataclass(frozen=True)
class Detections:
    boxes_xyxy: np.ndarray  # (N, 4) px in the frame
    scores: np.ndarray  # (N,)
    classes: np.ndarray  # (N,)


def preprocess(image_bgr: np.ndarray, imgsz: int) -> np.ndarray:
    """(1, 3, imgsz, imgsz) float32 RGB in [0, 1]; the frame is stretched (lumen frames are square)."""
    resized = cv2.resize(image_bgr, (imgsz, imgsz), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(resized[..., ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / 255.0


def postprocess(raw: np.ndarray, frame_wh: tuple[int, int], params: DetectorParams) -> Detections:
    """Decode YOLOv8 output (1, 4 + classes, anchors) into frame boxes after NMS."""
    pred = raw[0].T  # (anchors, 4 + classes)
    class_scores = pred[:, 4:]
    classes = np.argmax(class_scores, axis=1)
    scores = class_scores[np.arange(len(pred)), classes]
    keep = scores >= params.conf
    if not keep.any():
        return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
    cx, cy, w, h = pred[keep, :4].T
    scores, classes = scores[keep], classes[keep]
    sx, sy = frame_wh[0] / params.imgsz, frame_wh[1] / params.imgsz
    boxes = np.stack([(cx - w / 2) * sx, (cy - h / 2) * sy, (cx + w / 2) * sx, (cy + h / 2) * sy], axis=1)
    xywh = np.column_stack([boxes[:, 0], boxes[:, 1], boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
    kept = cv2.dnn.NMSBoxes(xywh.tolist(), scores.tolist(), params.conf, params.iou)
    chosen = np.asarray(kept, dtype=int).reshape(-1)[: params.max_det]
    return Detections(boxes[chosen].astype(np.float64), scores[chosen].astype(np.float64), classes[chosen])


class LumenDetector:
    """``detect(image_bgr) -> Detections`` with the backend chosen by the weights' suffix or by name."""

    def __init__(
        self,
        weights: str | Path,
        backend: str | None = None,
        params: DetectorParams = DetectorParams(),
        device: str = "cpu",
    ):
        self.weights = Path(weights)
        self.device = device
        if not self.weights.is_file():
            raise ConfigError(f"detector weights not found: {self.weights}")
        self.backend = backend or ("onnx" if self.weights.suffix == ".onnx" else "torch")
        self.params = params
        if self.backend == "onnx":
            self._run = self._onnx_runner()
        elif self.backend == "torch":
            self._run = self._torch_runner()
        else:
            raise ConfigError(f"detector backend {self.backend!r}: use torch or onnx")

    def _torch_runner(self):
        import torch

        from shared.torch_device import torch_device

        device = torch_device(self.device)
        self.device = str(device)
        torch.set_num_threads(self.params.threads)
        try:
            checkpoint = torch.load(self.weights, map_location="cpu", weights_only=False)
            model = (checkpoint.get("ema") or checkpoint["model"]).float().eval().to(device)
        except (KeyError, AttributeError, RuntimeError, ModuleNotFoundError) as exc:
            raise ConfigError(f"{self.weights} is not an ultralytics YOLO checkpoint: {exc}") from None

        def run(x: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                out = model(torch.from_numpy(x).to(device))
            return (out[0] if isinstance(out, (list, tuple)) else out).float().cpu().numpy()

        return run

    def _onnx_runner(self):
        from shared.onnx_session import onnx_session

        session, self.device = onnx_session(self.weights, self.params.threads, self.device, "detector")
        name = session.get_inputs()[0].name
        return lambda x: session.run(None, {name: x})[0]

    def detect(self, image_bgr: np.ndarray) -> Detections:
        h, w = image_bgr.shape[:2]
        return postprocess(self._run(preprocess(image_bgr, self.params.imgsz)), (w, h), self.params)
