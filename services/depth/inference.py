"""Depth from a frame with the trained U-Net, on onnxruntime (the default) or torch.

Both backends share the pre-processing (the frame shrunk to the network's input, RGB in [0, 1])
and the post-processing (log depth to mm, back at the frame's size), so their depth maps agree to
float rounding (``tests/services/depth/test_shipped_depth_onnx.py``). ``--weights`` takes the
``.onnx`` export (``bronchovo export depth``), which needs no torch in the process, or the ``.pt``
checkpoint, which torch runs on any device it sees.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

INPUT_SIZE = 128  # the network sees frames at this size; depth is resized back to the frame's

DepthEstimator = Callable[[np.ndarray], np.ndarray]  # BGR frame -> depth in mm at its size


def to_input_array(image_bgr: np.ndarray) -> np.ndarray:
    """(3, INPUT_SIZE, INPUT_SIZE) float32 RGB in [0, 1]."""
    small = cv2.resize(image_bgr, (INPUT_SIZE, INPUT_SIZE), interpolation=cv2.INTER_AREA)
    rgb = small[..., ::-1].astype(np.float32) / 255.0
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def to_depth_mm(log_depth: np.ndarray, frame_shape: tuple[int, ...]) -> np.ndarray:
    """The network's log-mm output as mm (float32) at the frame's own size."""
    depth = np.exp(log_depth).astype(np.float32)
    h, w = frame_shape[:2]
    return cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)


def load_depth_estimator(path: str | Path, threads: int = 1, device: str = "cpu") -> DepthEstimator:
    """The U-Net at ``path`` as ``estimate(image_bgr) -> depth_mm``, the backend by its suffix."""
    path = Path(path)
    if path.suffix == ".onnx":
        from shared.onnx_session import onnx_session

        session, _ = onnx_session(path, threads, device, "depth")
        name = session.get_inputs()[0].name

        def estimate(image_bgr: np.ndarray) -> np.ndarray:
            log_depth = session.run(None, {name: to_input_array(image_bgr)[None]})[0][0, 0]
            return to_depth_mm(log_depth, image_bgr.shape)

        return estimate
    from services.depth.network import load_depth_net, predict_depth_mm

    model = load_depth_net(path, threads, device)
    return lambda image_bgr: predict_depth_mm(model, image_bgr)
