"""Simulated test sequences for the offline benchmarks: frames as the source publishes them, the
depth service's maps, and the truth (for scoring only)."""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.messages import DepthEncoding, DepthMap, Frame, FrameEncoding
from shared.paths import default_weights


@dataclasses.dataclass(frozen=True)
class SimSequence:
    seed: int
    t_s: np.ndarray  # (N,)
    frames: list[Frame]
    depth: list[DepthMap] | None  # the depth network's estimate of each frame
    T_world_cam_true: np.ndarray  # (N, 4, 4), for scoring only


def stamp_ns_of(t_s: float) -> int:
    """A simulated frame's stamp: its simulated time, in ns."""
    return int(round(t_s * 1e9))


def frame_message(sim_frame, K: np.ndarray, encoding: FrameEncoding = FrameEncoding.BGR8) -> Frame:
    """A simulator frame as the source publishes it (BGR8 by default, as the source's own default)."""
    return Frame.from_image(
        sim_frame.image_bgr, seq=sim_frame.seq, stamp_ns=stamp_ns_of(sim_frame.t_s), K=K, encoding=encoding
    )


def forward_speed(t_s: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """v_z of pose i over (i-1, i), mm/s, along the earlier camera's optical axis; NaN for pose 0."""
    T = np.asarray(T_world_cam)
    out = np.full(len(T), np.nan)
    step = T[1:, :3, 3] - T[:-1, :3, 3]
    out[1:] = np.einsum("ij,ij->i", step, T[:-1, :3, 2]) / np.diff(t_s)
    return out


def render_sequence(
    seed: int,
    duration_s: float,
    fps: float = 10.0,
    randomize: bool = True,
    with_depth: bool = True,
    look: str | None = None,
) -> SimSequence:
    """Render a fly-through and, with ``with_depth``, run the shipped depth network on every frame.

    ``look`` (a preset of ``sim.render.LOOKS``, such as "phantom") replaces the randomised appearance."""
    from sim.simulation import SimConfig, Simulation

    randomize = randomize and look is None
    sim = Simulation(
        SimConfig(seed=seed, duration_s=duration_s, fps=fps, randomize=randomize, look=look or "default")
    )
    estimate = None
    if with_depth:
        from services.depth.inference import load_depth_estimator

        estimate = load_depth_estimator(default_weights("depth"), threads=2)
    t, frames, depth, truth = [], [], [], []
    for f in sim.frames():
        t.append(f.t_s)
        frames.append(frame_message(f, sim.intrinsics.K, FrameEncoding.JPEG))
        truth.append(f.T_world_cam)
        if estimate is not None:
            depth.append(
                DepthMap.from_mm(
                    estimate(f.image_bgr),
                    seq=f.seq,
                    stamp_ns=stamp_ns_of(f.t_s),
                    encoding=DepthEncoding.FLOAT16,
                )
            )
    return SimSequence(seed, np.array(t), frames, depth if with_depth else None, np.array(truth))
