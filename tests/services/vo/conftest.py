import dataclasses

import numpy as np
import pytest

from evaluation.sequences import frame_message
from shared.messages import DepthEncoding, DepthMap, Frame, FrameEncoding


@dataclasses.dataclass(frozen=True)
class SimRun:
    frames: list[Frame]  # JPEG, as the source publishes them
    depth_mm: list[np.ndarray]  # the simulator's depth, standing in for the depth network's
    T_world_cam: np.ndarray  # (N, 4, 4) truth, for the assertions only
    t_s: np.ndarray

    def gray(self, i: int) -> np.ndarray:
        import cv2

        return cv2.cvtColor(self.frames[i].image(), cv2.COLOR_BGR2GRAY)

    def depth_message(self, i: int) -> DepthMap:
        f = self.frames[i]
        return DepthMap.from_mm(
            self.depth_mm[i], seq=f.seq, stamp_ns=f.stamp_ns, encoding=DepthEncoding.FLOAT16
        )


@pytest.fixture(scope="session")
def sim_run() -> SimRun:
    """8 s of a fly-through of evaluation seed 5 (the mesh the detector test also builds)."""
    from sim.simulation import SimConfig, Simulation

    sim = Simulation(SimConfig(seed=5, duration_s=8.0, fps=10.0))
    frames, depth, poses, t = [], [], [], []
    for f in sim.frames():
        frames.append(frame_message(f, sim.intrinsics.K, FrameEncoding.JPEG))
        depth.append(f.depth_mm)
        poses.append(f.T_world_cam)
        t.append(f.t_s)
    return SimRun(frames, depth, np.array(poses), np.array(t))
