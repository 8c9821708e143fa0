"""The shipped detector: torch and onnxruntime agree, and it finds the simulator's lumens."""

from pathlib import Path

import numpy as np
import pytest

from services.detector.model import DetectorParams, LumenDetector
from services.detector.sort import iou_matrix
from sim.simulation import SimConfig, Simulation

MODELS = Path(__file__).resolve().parents[3] / "models"


@pytest.fixture(scope="module")
def frames():
    sim = Simulation(SimConfig(seed=5, duration_s=12.0))  # an evaluation seed: never trained on
    return list(sim.frames(step=6))


def test_torch_and_onnx_give_the_same_boxes(frames):
    torch_det = LumenDetector(MODELS / "lumen_yolov8n.pt", "torch", DetectorParams(threads=1))
    onnx_det = LumenDetector(MODELS / "lumen_yolov8n.onnx", "onnx", DetectorParams(threads=1))
    for frame in frames:
        a, b = torch_det.detect(frame.image_bgr), onnx_det.detect(frame.image_bgr)
        assert len(a.scores) == len(b.scores)
        if len(a.scores):
            assert np.allclose(a.boxes_xyxy, b.boxes_xyxy, atol=0.5)
            assert np.allclose(a.scores, b.scores, atol=1e-3)


def test_the_detector_finds_most_ground_truth_lumens(frames):
    detector = LumenDetector(MODELS / "lumen_yolov8n.onnx", params=DetectorParams(threads=1))
    found = total = 0
    for frame in frames:
        truth = np.array([b.box_xyxy for b in frame.lumens], dtype=float).reshape(-1, 4)
        det = detector.detect(frame.image_bgr)
        total += len(truth)
        if len(truth) and len(det.scores):
            found += int((iou_matrix(truth, det.boxes_xyxy).max(axis=1) >= 0.5).sum())
    assert total > 10
    assert found / total > 0.7


def test_bad_weights_are_a_clear_error(tmp_path):
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="nope.pt"):
        LumenDetector(tmp_path / "nope.pt")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="junk.onnx"):
        LumenDetector(tmp_path / "junk.onnx")
