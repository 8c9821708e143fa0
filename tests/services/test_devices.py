"""``--device`` for the perception networks: the GPU where asked and present, a clear error where not."""

from pathlib import Path

import numpy as np
import pytest
import torch

from services.depth.network import load_depth_net, predict_depth_mm
from services.detector.model import DetectorParams, LumenDetector
from shared.errors import ConfigError
from shared.torch_device import torch_device

MODELS = Path(__file__).resolve().parents[2] / "models"
HAS_CUDA = torch.cuda.is_available()


def _image(seed=0):
    from sim.simulation import SimConfig, Simulation

    sim = Simulation(SimConfig(seed=seed, duration_s=2.0))
    return next(iter(sim.frames())).image_bgr


def test_cpu_and_auto_resolve_and_nonsense_is_a_config_error():
    assert torch_device("cpu").type == "cpu"
    assert torch_device("auto").type == ("cuda" if HAS_CUDA else "cpu")
    for bad in ("tpu", "gpu0", "cuda:99"):
        with pytest.raises(ConfigError, match="--device"):
            torch_device(bad)


@pytest.mark.skipif(HAS_CUDA, reason="checks the error where no GPU is")
def test_asking_for_cuda_without_one_says_so():
    with pytest.raises(ConfigError, match="sees no CUDA device"):
        torch_device("cuda")
    with pytest.raises(ConfigError, match="sees no CUDA device"):
        LumenDetector(MODELS / "lumen_yolov8n.pt", "torch", device="cuda")
    with pytest.raises(ConfigError, match="sees no CUDA device"):
        load_depth_net(MODELS / "depth_unet.pt", device="cuda")


@pytest.mark.gpu
def test_the_detector_on_the_gpu_finds_the_same_boxes_as_on_the_cpu():
    image = _image()
    cpu = LumenDetector(MODELS / "lumen_yolov8n.pt", "torch", DetectorParams(threads=1), device="cpu")
    gpu = LumenDetector(MODELS / "lumen_yolov8n.pt", "torch", DetectorParams(threads=1), device="cuda")
    assert gpu.device.startswith("cuda")
    a, b = cpu.detect(image), gpu.detect(image)
    assert len(a.scores) == len(b.scores)
    np.testing.assert_allclose(a.boxes_xyxy, b.boxes_xyxy, atol=0.5)


@pytest.mark.gpu
def test_the_depth_network_on_the_gpu_matches_the_cpu():
    image = _image()
    cpu = predict_depth_mm(load_depth_net(MODELS / "depth_unet.pt", device="cpu"), image)
    gpu_net = load_depth_net(MODELS / "depth_unet.pt", device="cuda")
    assert next(gpu_net.parameters()).is_cuda
    np.testing.assert_allclose(predict_depth_mm(gpu_net, image), cpu, rtol=1e-2)
