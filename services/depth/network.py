"""A small monocular depth network (a U-Net), its loss, metrics and training on simulator depth.

Scale. Monocular depth is scale-ambiguous in general, but the simulator's
airways have human dimensions and its camera fixed intrinsics, so the network
is trained to predict metric depth (log mm) with a scale-invariant loss plus a
weak scale term. Metrics are reported both ways: metric (as predicted) and
median-scaled (each prediction scaled so its median matches the truth, the
usual protocol for monocular depth). The heading needs only relative depth:
the 80th percentile inside a box and the ratio of the boxes' weights are both
unchanged by a global scale.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 - the usual name

from services.depth.inference import INPUT_SIZE, to_depth_mm, to_input_array
from shared.depth_png import depth_from_png
from shared.errors import ConfigError

log = logging.getLogger(__name__)

MIN_DEPTH_MM = 0.5
MAX_DEPTH_MM = 400.0


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class DepthNet(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> log depth in mm (B, 1, H, W)."""

    mean: torch.Tensor  # buffers, registered in __init__
    std: torch.Tensor

    def __init__(self, widths: tuple[int, ...] = (16, 32, 64, 96)) -> None:
        super().__init__()
        self.widths = widths
        self.enc = nn.ModuleList()
        c = 3
        for w in widths:
            self.enc.append(_block(c, w, stride=2))
            c = w
        self.dec = nn.ModuleList()
        for w_skip, w in zip(reversed(widths[:-1]), reversed(widths[1:]), strict=True):
            self.dec.append(_block(w + w_skip, w_skip))
        self.head = nn.Conv2d(widths[0], 1, 3, 1, 1)
        self.register_buffer("mean", torch.tensor([0.5, 0.3, 0.25]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.25, 0.2, 0.2]).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        x = (x - self.mean) / self.std
        skips = []
        for enc in self.enc:
            x = enc(x)
            skips.append(x)
        x = skips.pop()
        for dec in self.dec:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = dec(torch.cat([x, skip], dim=1))
        x = F.interpolate(self.head(x), size=size, mode="bilinear", align_corners=False)
        return x + float(np.log(30.0))  # start near a typical airway depth


def to_input(image_bgr: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(to_input_array(image_bgr))


def silog_loss(
    log_pred: torch.Tensor,
    log_true: torch.Tensor,
    mask: torch.Tensor,
    variance_focus: float = 0.85,
    scale_weight: float = 0.15,
) -> torch.Tensor:
    """Scale-invariant log loss (Eigen et al.) with a weak term on the mean log error (metric scale)."""
    d = (log_pred - log_true)[mask]
    if d.numel() == 0:
        return log_pred.sum() * 0.0
    mean = d.mean()
    return (
        torch.sqrt(torch.clamp((d * d).mean() - variance_focus * mean * mean, min=1e-8))
        + scale_weight * mean.abs()
    )


def depth_metrics(pred_mm: np.ndarray, true_mm: np.ndarray, median_scaled: bool) -> dict[str, float]:
    """AbsRel, RMSE (mm) and delta < 1.25 over valid pixels."""
    valid = np.isfinite(true_mm) & (true_mm > MIN_DEPTH_MM) & (true_mm < MAX_DEPTH_MM)
    p, t = pred_mm[valid].astype(np.float64), true_mm[valid].astype(np.float64)
    if median_scaled:
        p = p * np.median(t) / max(np.median(p), 1e-9)
    ratio = np.maximum(p / t, t / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - t) / t)),
        "rmse_mm": float(np.sqrt(np.mean((p - t) ** 2))),
        "delta_1_25": float(np.mean(ratio < 1.25)),
    }


def _read_png(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ConfigError(f"{path}: not a readable image")
    return image


class DepthPairs(torch.utils.data.Dataset):
    """(image, log depth, mask) from a ``sim dataset`` folder's images/<split> and depth/<split>."""

    def __init__(self, root: str | Path, split: str, augment: bool = False) -> None:
        root = Path(root)
        self.images = sorted((root / "images" / split).glob("*.png"))
        if not self.images:
            raise ConfigError(f"no images in {root / 'images' / split}")
        self.depths = [root / "depth" / split / p.name for p in self.images]
        missing = [d for d in self.depths if not d.exists()]
        if missing:
            raise ConfigError(f"depth missing for {len(missing)} images, e.g. {missing[0]}")
        self.augment = augment

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int):
        image = _read_png(self.images[i], cv2.IMREAD_COLOR)
        depth = depth_from_png(_read_png(self.depths[i], cv2.IMREAD_UNCHANGED))
        depth = cv2.resize(depth, (INPUT_SIZE, INPUT_SIZE), interpolation=cv2.INTER_NEAREST)
        x = to_input(image)
        if self.augment:
            gain = torch.empty(3, 1, 1).uniform_(0.8, 1.2)
            x = torch.clamp(x * gain * float(np.random.uniform(0.7, 1.3)), 0, 1)
            if np.random.rand() < 0.5:
                x, depth = torch.flip(x, dims=[2]), depth[:, ::-1].copy()
        mask = (depth > MIN_DEPTH_MM) & (depth < MAX_DEPTH_MM)
        log_depth = np.log(np.clip(depth, MIN_DEPTH_MM, MAX_DEPTH_MM))
        return x, torch.from_numpy(log_depth[None].astype(np.float32)), torch.from_numpy(mask[None])


@dataclasses.dataclass(frozen=True)
class DepthTrainParams:
    epochs: int = 15
    batch: int = 16
    lr: float = 2e-3
    threads: int = 2
    seed: int = 0
    init: str | None = None  # weights to fine-tune from (a checkpoint of this network), else random


def evaluate(model: DepthNet, dataset: DepthPairs) -> dict[str, dict[str, float]]:
    model.eval()
    rows: dict[str, list[dict[str, float]]] = {"metric": [], "median_scaled": []}
    with torch.no_grad():
        for i in range(len(dataset)):
            x, log_true, mask = dataset[i]
            pred = torch.exp(model(x[None]))[0, 0].numpy()
            true = np.exp(log_true[0].numpy())
            true[~mask[0].numpy()] = 0
            rows["metric"].append(depth_metrics(pred, true, False))
            rows["median_scaled"].append(depth_metrics(pred, true, True))
    return {k: {m: float(np.mean([r[m] for r in v])) for m in v[0]} for k, v in rows.items()}


def train_depth(
    dataset_root: str | Path, out: str | Path, params: DepthTrainParams = DepthTrainParams(), progress=print
) -> dict:
    """Train on <root>/images/train, evaluate on images/val; saves weights and returns the card data."""
    torch.manual_seed(params.seed)
    np.random.seed(params.seed)
    torch.set_num_threads(params.threads)
    train = DepthPairs(dataset_root, "train", augment=True)
    val = DepthPairs(dataset_root, "val")
    loader = torch.utils.data.DataLoader(train, batch_size=params.batch, shuffle=True, num_workers=0)
    model = load_depth_net(params.init, threads=params.threads).train() if params.init else DepthNet()
    optimiser = torch.optim.AdamW(model.parameters(), lr=params.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, params.lr, total_steps=params.epochs * len(loader)
    )
    t0 = time.time()
    for epoch in range(params.epochs):
        model.train()
        losses = []
        for x, log_true, mask in loader:
            loss = silog_loss(model(x), log_true, mask)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            losses.append(loss.item())
        progress(
            f"depth epoch {epoch + 1}/{params.epochs}: loss {np.mean(losses):.4f} ({time.time() - t0:.0f} s)"
        )
    metrics = evaluate(model, val)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "widths": model.widths, "input_size": INPUT_SIZE}, out)
    card = {
        "train_images": len(train),
        "val_images": len(val),
        "epochs": params.epochs,
        "batch": params.batch,
        "lr": params.lr,
        "init": params.init,
        "seconds": time.time() - t0,
        "val_metrics": metrics,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    out.with_suffix(".json").write_text(json.dumps(card, indent=2))
    return card


def load_depth_net(path: str | Path, threads: int = 1, device: str = "cpu") -> DepthNet:
    """The U-Net from its checkpoint, on ``device`` (see :func:`shared.torch_device.torch_device`)."""
    from shared.torch_device import torch_device

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"depth weights not found: {path}")
    target = torch_device(device)
    torch.set_num_threads(threads)
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    model = DepthNet(tuple(checkpoint["widths"]))
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval().to(target)


def predict_depth_mm(model: DepthNet, image_bgr: np.ndarray) -> np.ndarray:
    """Metric depth (mm, HxW float32) at the frame's own size, on whichever device the model is."""
    device = next(model.parameters()).device
    with torch.no_grad():
        log_depth = model(to_input(image_bgr)[None].to(device))[0, 0].cpu().numpy()
    return to_depth_mm(log_depth, image_bgr.shape)


def export_depth_onnx(weights: str | Path, out: str | Path) -> Path:
    """The checkpoint as ONNX (opset 17, a static 1x3xINPUT_SIZE^2 input) that onnxruntime runs."""
    model = load_depth_net(weights)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros(1, 3, INPUT_SIZE, INPUT_SIZE)
    # The TorchScript exporter: the dynamo one needs onnxscript, which nothing else here uses.
    torch.onnx.export(
        model,
        (example,),  # torch.onnx.export wraps a lone tensor so; its annotation asks for the tuple
        str(out),
        input_names=["image"],
        output_names=["log_depth_mm"],
        opset_version=17,
        dynamo=False,
    )
    return out
