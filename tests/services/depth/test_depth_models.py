import numpy as np
import pytest
import torch

from services.depth.network import DepthNet, depth_metrics, predict_depth_mm, silog_loss
from services.depth.photometric import photometric_depth_mm


def test_metrics_are_zero_error_for_the_truth_and_scale_free_when_median_scaled():
    true = np.random.default_rng(0).uniform(5, 80, (32, 32)).astype(np.float32)
    perfect = depth_metrics(true, true, median_scaled=False)
    assert perfect["abs_rel"] == 0 and perfect["rmse_mm"] == 0 and perfect["delta_1_25"] == 1
    doubled = depth_metrics(2 * true, true, median_scaled=False)
    assert doubled["abs_rel"] == pytest.approx(1.0) and doubled["delta_1_25"] == 0
    assert depth_metrics(2 * true, true, median_scaled=True)["abs_rel"] == pytest.approx(0, abs=1e-6)


def test_silog_is_blind_to_scale_but_for_its_weak_scale_term():
    log_true = torch.rand(1, 1, 8, 8) * 3
    mask = torch.ones_like(log_true, dtype=torch.bool)
    invariant = silog_loss(log_true + 1.0, log_true, mask, variance_focus=1.0, scale_weight=0.0)
    assert float(invariant) < 1e-3  # a pure scale error costs nothing at full variance focus
    noisy = silog_loss(
        log_true + torch.rand_like(log_true), log_true, mask, variance_focus=1.0, scale_weight=0.0
    )
    assert float(noisy) > 0.1
    # The defaults keep a little of the scale: sqrt(1 - 0.85) for the shift, plus 0.15 |mean|.
    assert float(silog_loss(log_true + 1.0, log_true, mask)) == pytest.approx(np.sqrt(0.15) + 0.15, abs=1e-3)


def test_the_network_learns_a_depth_that_follows_brightness():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = DepthNet((8, 16))
    optimiser = torch.optim.Adam(model.parameters(), 3e-3)
    xs, ys = [], []
    for _ in range(8):
        depth = rng.uniform(10, 60) * np.ones((32, 32), np.float32)
        depth[:, :16] *= 2
        xs.append(torch.full((3, 32, 32), 0.0) + torch.from_numpy(30.0 / depth)[None] * 0.5)
        ys.append(torch.from_numpy(np.log(depth))[None])
    x, y = torch.stack(xs), torch.stack(ys)
    mask = torch.ones_like(y, dtype=torch.bool)
    first = silog_loss(model(x), y, mask).item()
    for _ in range(150):
        loss = silog_loss(model(x), y, mask)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < 0.5 * first
    image = np.zeros((48, 64, 3), np.uint8)
    assert predict_depth_mm(model.eval(), image).shape == (48, 64)


def test_photometric_depth_is_deeper_where_darker_and_scaled_to_the_median():
    image = np.full((64, 64, 3), 200, np.uint8)
    image[20:40, 20:40] = 40  # a dark distal lumen
    depth = photometric_depth_mm(image, blur_px=0)
    assert depth[30, 30] > 3 * depth[5, 5]
    assert np.median(depth) == pytest.approx(25.0, rel=1e-3)
