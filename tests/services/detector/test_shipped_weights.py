"""The shipped detector: torch and onnxruntime agree, the int8 model finds the float one's lumens,
and each finds the simulator's."""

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
    compared = 0
    for frame in frames:
        a, b = torch_det.detect(frame.image_bgr), onnx_det.detect(frame.image_bgr)
        assert len(a.scores) == len(b.scores)
        assert np.allclose(a.boxes_xyxy, b.boxes_xyxy, atol=0.5)
        assert np.allclose(a.scores, b.scores, atol=1e-3)
        compared += len(a.scores)
    assert compared > 10  # boxes were compared, not only empty frames


def test_the_int8_model_finds_the_float_models_lumens_again(frames):
    """Its head kept in float (services/detector/quantize.py), the int8 model loses almost nothing:
    quantised with it, the scores round to zero and it finds no lumen at all."""
    from bronchovo.commands.export import detection_agreement

    params = DetectorParams(threads=1)
    agreement = detection_agreement(
        LumenDetector(MODELS / "lumen_yolov8n.onnx", params=params),
        LumenDetector(MODELS / "lumen_yolov8n_int8.onnx", params=params),
        [f.image_bgr for f in frames],
    )
    assert agreement["reference_boxes"] > 10
    assert agreement["found_again"] >= 0.9
    extra = agreement["candidate_boxes"] - agreement["reference_boxes"]
    assert abs(extra) <= 0.1 * agreement["reference_boxes"]


@pytest.mark.parametrize("weights", ["lumen_yolov8n.onnx", "lumen_yolov8n_int8.onnx"])
def test_the_detector_finds_most_ground_truth_lumens(frames, weights):
    detector = LumenDetector(MODELS / weights, params=DetectorParams(threads=1))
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
