"""The clean input each service's fuzz target ends with, after the garbage, and that
``test_service_loops.py`` feeds the real loops: what the service must still handle correctly.

Clean runs start far from (and between) the seqs the fuzzer uses.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest

from shared.camera import Intrinsics
from shared.messages import Frame, Heading, Looming, Message, TrackingState, VoPose
from tests.fuzz import strategies as hs

CLEAN_SEQ = 10**13
CLEAN_T0_NS = 10**18

# The detector: two dark lumens on a bright wall, and the shipped ONNX network.
DETECTOR_SIZE = 128


def detector_lumen_image() -> np.ndarray:
    image = np.full((DETECTOR_SIZE, DETECTOR_SIZE, 3), 150, np.uint8)
    cv2.circle(image, (80, 50), 14, (20, 20, 30), -1)
    cv2.circle(image, (40, 80), 10, (20, 20, 30), -1)
    return cv2.GaussianBlur(image, (0, 0), 3)


DETECTOR_FRAMES = [
    Frame.from_image(
        detector_lumen_image(),
        seq=CLEAN_SEQ + k,
        stamp_ns=k,
        K=Intrinsics.default_for(DETECTOR_SIZE, DETECTOR_SIZE).K,
    )
    for k in range(8)
]


@functools.cache
def lumen_detector():
    """The shipped detector network, on one thread; the test is skipped without its weights."""
    from services.detector.model import DetectorParams, LumenDetector
    from shared.paths import models_dir

    weights = models_dir() / "lumen_yolov8n.onnx"
    if not weights.is_file():
        pytest.skip("no detector weights in models/")
    return LumenDetector(weights, "onnx", DetectorParams(threads=1))


# The depth service: one dark lumen, and a lumen box around it.
DEPTH_SIZE = 64
DEPTH_K = Intrinsics.default_for(DEPTH_SIZE, DEPTH_SIZE).K
DEPTH_BOX = np.array([36.0, 12.0, 56.0, 32.0])  # around the dark lumen of the clean frames


def depth_lumen_image() -> np.ndarray:
    """A bright wall with one dark lumen up and to the right: photometrically, the deep part."""
    image = np.full((DEPTH_SIZE, DEPTH_SIZE, 3), 170, np.uint8)
    cv2.circle(image, (46, 22), 7, (15, 15, 15), -1)
    return cv2.GaussianBlur(image, (0, 0), 1.5)


DEPTH_IMAGE = depth_lumen_image()

# The VO: a textured scene the camera moves through.
VO_SIZE = 96
VO_K = Intrinsics.default_for(VO_SIZE, VO_SIZE).K


class VoScene:
    """Bright blobs at random depths, seen by a camera moving forward (and a little sideways)."""

    def __init__(self, seed: int = 1) -> None:
        rng = np.random.default_rng(seed)
        n = 400
        self.points = np.c_[rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(40, 120, n)]
        self.shade = rng.uniform(60, 255, n)

    def image(self, k: int) -> np.ndarray:
        X = self.points - [0.8 * k, 0.3 * k, 1.5 * k]
        front = X[:, 2] > 5
        uv = X[front] @ VO_K.T
        uv = uv[:, :2] / uv[:, 2:3]
        image = np.full((VO_SIZE, VO_SIZE), 30, np.float32)
        for (u, v), shade, z in zip(uv, self.shade[front], X[front, 2], strict=True):
            if -5 < u < VO_SIZE + 5 and -5 < v < VO_SIZE + 5:
                centre = (int(round(u * 4)), int(round(v * 4)))
                cv2.circle(image, centre, max(4, int(240 / z)), float(shade), -1, cv2.LINE_AA, shift=2)
        image = cv2.GaussianBlur(image, (0, 0), 0.8)
        return cv2.cvtColor(image.clip(0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


VO_IMAGES = [VoScene().image(k) for k in range(16)]

# The observer: a straight insertion at constant speed.
OBSERVER_CLEAN_DT_NS = 1_000_000_000  # 1 s apart: each step integrates 20 of the observer's dt
OBSERVER_SPEED_MM_S = 10.0


def observer_clean_messages(k: int) -> list[Message]:
    """Frame k of a straight insertion along the world x axis (the camera's z), VO tracking."""
    seq, stamp = CLEAN_SEQ + k, CLEAN_T0_NS + k * OBSERVER_CLEAN_DT_NS
    T = np.eye(4)
    T[:3, :3] = hs.R_BODY_CAM
    T[:3, 3] = [OBSERVER_SPEED_MM_S * k, 0.0, 0.0]
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))
    return [
        VoPose(seq, stamp, T, TrackingState.TRACKING, 100, "flow"),
        Heading(seq, stamp, True, np.array([0.0, 0.0, 1.0]), None, 0.0, 0.0, *empty),
        Looming(seq, stamp, 20.0, 0.2, OBSERVER_SPEED_MM_S, 100, True),
    ]
