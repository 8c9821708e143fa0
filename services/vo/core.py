"""The VO service's pure steps: a frame gives a VO pose and a looming cue; depth maps are kept to help both.

Depth maps come from the depth service a few frames late, so neither step
waits for one: the VO (which scales its map by depth) and the looming cue
(which needs the depth of the earlier frame of its pair) each use the newest
depth map at or before the previous frame's seq, if it is at most
``DEPTH_LAG`` frames older; otherwise they do without. Never the current
frame's own map: whether it has arrived is a matter of timing, and the same
frames must give the same poses live and offline.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import cv2
import numpy as np

from services.vo.looming import LoomingConfig, LoomingEstimator
from services.vo.odometry import MonocularVO, VoConfig
from shared.messages import DepthMap, Frame, Looming, TrackingState, VoPose

DEPTH_WINDOW = 8  # depth maps kept, by seq
DEPTH_LAG = 3  # how many frames older than wanted a depth map may be


@dataclasses.dataclass
class VoCounters:
    frames: int = 0
    with_depth: int = 0  # frames whose VO step had a depth map
    looming_with_depth: int = 0
    losses: int = 0
    keyframes: int = 0
    vo_s: float = 0.0  # time spent in the VO step, s
    looming_s: float = 0.0  # time spent in the looming cue, s


class VoCore:
    """``update_frame(frame) -> (VoPose, Looming | None)``; ``update_depth(depth)`` keeps it for later."""

    def __init__(
        self, vo_config: VoConfig | None = None, looming_config: LoomingConfig | None = None
    ) -> None:
        self.vo_config = vo_config or VoConfig()
        self.looming_config = looming_config or LoomingConfig()
        self._vo: MonocularVO | None = None
        self._looming: LoomingEstimator | None = None
        self._K: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        self._depth: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._prev: tuple[int, VoPose] | None = None
        self._start: np.ndarray | None = None
        self.counters = VoCounters()

    def reset(self) -> None:
        """Forget the camera: the next frame starts a new VO and looming pair."""
        self._K = None

    def start_from(self, T_world_cam: np.ndarray) -> None:
        """Start the next VO at this pose instead of the origin (a restart, continuing the fused pose)."""
        self._start = np.array(T_world_cam, dtype=np.float64)

    def update_depth(self, depth: DepthMap) -> None:
        self._depth[depth.seq] = depth.depth_mm()
        self._depth.move_to_end(depth.seq)
        while len(self._depth) > DEPTH_WINDOW:
            self._depth.popitem(last=False)

    def _depth_at(self, seq: int) -> np.ndarray | None:
        best = max((s for s in self._depth if seq - DEPTH_LAG <= s <= seq), default=None)
        return None if best is None else self._depth[best]

    def update_frame(self, frame: Frame) -> tuple[VoPose, Looming | None]:
        size = (frame.width, frame.height)
        if self._K is None or not np.array_equal(self._K, frame.K) or size != self._size:
            # A new camera (or the first frame): start over; a pose from another K means nothing.
            self._size = size
            self._K = frame.K.copy()
            self._vo = MonocularVO(self._K, self.vo_config, self._start)
            self._start = None
            self._looming = LoomingEstimator(self._K, self.looming_config)
            self._prev = None
        # RANSAC draws from OpenCV's global RNG: seeding it per frame makes a replay of the same
        # frames give the same poses, whatever ran before.
        cv2.setRNGSeed(frame.seq)
        gray = cv2.cvtColor(frame.image(), cv2.COLOR_BGR2GRAY)
        # The previous frame's depth at the newest: whether this frame's own map has arrived yet
        # depends on timing, and a VO that depended on it would differ between runs.
        depth_now = self._depth_at(frame.seq - 1)
        start = time.perf_counter()
        estimate = self._vo.update(gray, depth_now)
        self.counters.vo_s += time.perf_counter() - start
        c = self.counters
        c.frames += 1
        c.with_depth += depth_now is not None
        c.losses += estimate.state is TrackingState.LOST
        c.keyframes += estimate.keyframe
        pose = VoPose(
            frame.seq,
            frame.stamp_ns,
            estimate.T_world_cam,
            estimate.state,
            estimate.n_inliers,
            self.vo_config.backend,
        )

        R_cur_prev = None
        depth_prev = None
        if self._prev is not None:
            prev_seq, prev_pose = self._prev
            depth_prev = self._depth_at(prev_seq)
            tracked = (TrackingState.TRACKING, TrackingState.TRACKING)
            if (prev_pose.state, pose.state) == tracked:
                R_cur_prev = pose.T_world_cam[:3, :3].T @ prev_pose.T_world_cam[:3, :3]
        start = time.perf_counter()
        cue = self._looming.update(gray, frame.stamp_ns / 1e9, depth_prev, R_cur_prev)
        c.looming_s += time.perf_counter() - start
        self._prev = (frame.seq, pose)
        if cue is None:
            return pose, None
        c.looming_with_depth += cue.speed_mm_s is not None
        looming = Looming(
            frame.seq,
            frame.stamp_ns,
            cue.rho_dot_median,
            cue.rho_rate_median,
            cue.speed_mm_s,
            cue.n_features,
            cue.valid,
        )
        return pose, looming
