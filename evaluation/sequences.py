"""Simulated test sequences for the offline benchmarks: frames as the source publishes them, the
depth service's maps, and the truth (for scoring only)."""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.messages import DepthEncoding, DepthMap, Frame, FrameEncoding
from shared.paths import models_dir


@dataclasses.dataclass(frozen=True)
class SimSequence:
    seed: int
    t_s: np.ndarray  # (N,)
    frames: list[Frame]
    depth: list[DepthMap] | None  # the depth network's estimate of each frame
    T_world_cam_true: np.ndarray  # (N, 4, 4), for scoring only


def render_sequence(
    seed: int, duration_s: float, fps: float = 10.0, randomize: bool = True, with_depth: bool = True
) -> SimSequence:
    """Render a fly-through and, with ``with_depth``, run the shipped depth network on every frame."""
    from sim.simulation import SimConfig, Simulation

    sim = Simulation(SimConfig(seed=seed, duration_s=duration_s, fps=fps, randomize=randomize))
    estimate = None
    if with_depth:
        from services.depth.network import load_depth_net, predict_depth_mm

        net = load_depth_net(models_dir() / "depth_unet.pt", threads=2)
        estimate = lambda image: predict_depth_mm(net, image)  # noqa: E731
    t, frames, depth, truth = [], [], [], []
    for f in sim.frames():
        stamp_ns = int(round(f.t_s * 1e9))
        t.append(f.t_s)
        frames.append(
            Frame.from_image(
                f.image_bgr, seq=f.seq, stamp_ns=stamp_ns, K=sim.intrinsics.K, encoding=FrameEncoding.JPEG
            )
        )
        truth.append(f.T_world_cam)
        if estimate is not None:
            depth.append(
                DepthMap.from_mm(
                    estimate(f.image_bgr), seq=f.seq, stamp_ns=stamp_ns, encoding=DepthEncoding.FLOAT16
                )
            )
    return SimSequence(seed, np.array(t), frames, depth if with_depth else None, np.array(truth))
