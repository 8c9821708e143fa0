"""The shipped depth network's ONNX export, which the depth service runs by default: the same depth
as the torch checkpoint it was exported from, and one clear error for a file it cannot load."""

import numpy as np
import pytest

from services.depth.inference import load_depth_estimator
from shared.errors import ConfigError
from shared.paths import default_weights, models_dir


def test_the_default_is_the_onnx_export_and_it_gives_the_checkpoints_depth():
    from sim.simulation import SimConfig, Simulation

    assert default_weights("depth").suffix == ".onnx"
    onnx = load_depth_estimator(default_weights("depth"))
    torch = load_depth_estimator(models_dir() / "depth_unet.pt")
    sim = Simulation(SimConfig(seed=5, duration_s=6.0, randomize=True))  # an evaluation seed
    frames = list(sim.frames(step=15))
    assert len(frames) >= 3
    for frame in frames:
        a, b = onnx(frame.image_bgr), torch(frame.image_bgr)
        assert a.shape == b.shape == frame.image_bgr.shape[:2]
        assert np.max(np.abs(a / b - 1)) < 1e-4


def test_a_missing_or_broken_onnx_file_is_named_in_one_error(tmp_path):
    with pytest.raises(ConfigError, match="nope.onnx"):
        load_depth_estimator(tmp_path / "nope.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="junk.onnx"):
        load_depth_estimator(tmp_path / "junk.onnx")
