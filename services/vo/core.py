"""The VO service's pure steps: a frame gives a VO pose and a looming cue; depth maps are kept to help both.

Which depth map each step uses, and what happens to frames out of order: see :class:`VoCore`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time

import cv2
import numpy as np

from services.vo.features import FEATURE_MARGIN_PX, local_contrast
from services.vo.looming import LoomingConfig, LoomingCue, LoomingEstimator
from services.vo.loops import LoopCloser, LoopConfig
from services.vo.odometry import MonocularVO, VoConfig, VoEstimate
from shared.fov import inner_mask
from shared.messages import DepthMap, Frame, Looming, TrackingState, VoPose

log = logging.getLogger(__name__)

DEPTH_WINDOW = 8  # depth maps kept, by seq
DEPTH_LAG = 3  # how many frames older than wanted a depth map may be
MIN_STEP_S = 1 / 60  # the shortest frame interval the speed gate allows for (stamps can bunch up)
RESTART_SEQS = 64  # a frame this many seqs from the last belongs to another run
MAX_START_MM = 1e6  # a fused position this far out is no place to resume from (the observer's own bound)
BOTH_TRACKED = (TrackingState.TRACKING, TrackingState.TRACKING)  # a step the VO itself made, frame to frame


@dataclasses.dataclass
class VoCounters:
    frames: int = 0
    with_depth: int = 0  # frames whose VO step had a depth map
    looming_with_depth: int = 0
    losses: int = 0
    keyframes: int = 0
    duplicates: int = 0  # frames with the last frame's seq and stamp, not stepped again
    late: int = 0  # older frames of this run, not stepped
    restarts: int = 0  # the seqs began again: the VO started over
    jumps: int = 0  # the seqs jumped far ahead
    stale: int = 0  # frames far from the run that the next frame did not confirm
    stamp_backwards: int = 0  # newer frames stamped at or before the last: no looming cue
    depth_size_mismatch: int = 0  # depth maps of another size than the frames, not used
    invalid: int = 0  # VO estimates or looming cues that were not finite (or not rigid), dropped
    too_fast: int = 0  # tracked steps faster than a scope moves (VoConfig.max_speed_mm_s): a new map
    vo_s: float = 0.0  # time spent in the VO step, s
    looming_s: float = 0.0  # time spent in the looming cue, s
    loops_s: float = 0.0  # time spent closing loops (places, recognition, the pose graph), s


class VoCore:
    """``update_frame(frame) -> (VoPose, Looming | None)``; ``update_depth(depth)`` keeps it for later.

    Depth maps come from the depth service a few frames late, so neither step
    waits for one: the VO (which scales its map by depth) and the looming cue
    (which needs the depth of the earlier frame of its pair) each use the newest
    depth map at or before the previous frame's seq, if it is at most
    ``DEPTH_LAG`` frames older; otherwise they do without. Never the current
    frame's own map: whether it has arrived is a matter of timing, and the same
    frames must give the same poses live and offline. A depth map of another size
    than the frames is not used (``depth_size_mismatch``).

    Frames out of order (each counted in :class:`VoCounters`). The service
    publishes one pose per frame it is handed, so a frame that is not stepped
    still gets one:

    - a *duplicate* (the seq and stamp of the last frame) is not stepped again:
      its pose is the last one, republished, with no looming cue;
    - a *late* frame (an older seq of this run) is not stepped, since the map has
      moved on: its pose is the current one, ``lost`` (no estimate for that frame);
    - a frame far from the run (more than ``RESTART_SEQS`` seqs either way), or at
      an older seq but stamped later (a restarted source), is *held* like a late
      one. If the next frame continues from it, a new run has begun: behind, the
      VO and the looming cue start over at the origin (``restarts``); ahead, the
      VO starts a new map where it is and the cue a new pair (``jumps``); if not,
      the held frame was ``stale``. One stray frame
      therefore costs nothing, and a restarted source one frame;
    - a newer frame stamped at or before the last one (``stamp_backwards``) is
      stepped, but gives no looming cue: its dt, the stamp difference, is not > 0.

    An estimate that is not finite or not a rigid pose, or a looming cue that is
    not finite, is not published (``invalid``): the VO starts a new map at its
    last good pose, and the cue is published as not valid.
    """

    def __init__(
        self,
        vo_config: VoConfig | None = None,
        looming_config: LoomingConfig | None = None,
        loop_config: LoopConfig | None = None,
    ) -> None:
        """``loop_config``: close loops on revisits and publish the corrected poses (None: the VO's own)."""
        self.vo_config = vo_config or VoConfig()
        self.looming_config = looming_config or LoomingConfig()
        self.loop_config = loop_config
        self._vo: MonocularVO | None = None
        self._looming: LoomingEstimator | None = None
        self.loops: LoopCloser | None = None
        self._prev_raw: np.ndarray | None = None  # the last stepped frame's pose as the VO gave it
        self._K: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        self._depth: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._prev: tuple[int, VoPose] | None = None  # the last frame stepped and its pose
        self._held: tuple[int, int] | None = None  # (seq, stamp) of a frame far from the run
        self._start: np.ndarray | None = None
        self._mask_png: bytes | None = None  # the frames' valid-pixel mask, as last seen
        self._valid_mask: np.ndarray | None = None
        self._feature_mask: np.ndarray | None = None  # and shrunk to where features may be found
        self.counters = VoCounters()

    def reset(self) -> None:
        """Forget the camera: the next frame starts a new VO and looming pair."""
        self._K = None

    def restart_here(self) -> None:
        """Start over on the next frame (a new map) at the last pose, not at the origin."""
        if self._prev is not None:
            self.start_from(self._prev[1].T_world_cam)
        self.reset()

    def start_from(self, T_world_cam: np.ndarray) -> None:
        """Start the next VO at this pose instead of the origin (a restart, continuing the fused pose).

        A pose that is not rigid, or farther out than ``MAX_START_MM``, is not one to continue from
        (counted ``invalid``): the VO starts at the origin, as on a cold start.
        """
        T = np.array(T_world_cam, dtype=np.float64)
        if not is_rigid(T) or np.abs(T[:3, 3]).max() > MAX_START_MM:
            self.counters.invalid += 1
            log.warning("vo: not resuming from a pose at %s: no tip is there", T[:3, 3])
            return
        self._start = T

    def update_depth(self, depth: DepthMap) -> None:
        depth_mm = depth.depth_mm()
        if self._size is not None and depth_mm.shape != (self._size[1], self._size[0]):
            self.counters.depth_size_mismatch += 1
            return
        self._depth[depth.seq] = depth_mm
        self._depth.move_to_end(depth.seq)
        if self.loops is not None:
            self.loops.add_depth(depth.seq, depth_mm)
        while len(self._depth) > DEPTH_WINDOW:
            self._depth.popitem(last=False)

    def _depth_at(self, seq: int) -> np.ndarray | None:
        """The newest depth map at or before ``seq`` (at most DEPTH_LAG older), of the frames' size."""
        shape = None if self._size is None else (self._size[1], self._size[0])
        fits = [
            s
            for s, d in self._depth.items()
            if seq - DEPTH_LAG <= s <= seq and (shape is None or d.shape == shape)
        ]
        return self._depth[max(fits)] if fits else None

    def _new_camera(self, frame: Frame, start: np.ndarray | None) -> None:
        self._size = (frame.width, frame.height)
        self._K = frame.K.copy()
        self._vo = MonocularVO(self._K, self.vo_config, start)
        self._looming = LoomingEstimator(self._K, self.looming_config)
        self.loops = None if self.loop_config is None else LoopCloser(self._K, self.loop_config)
        self._apply_feature_mask()
        self._prev = self._held = None
        shape = (frame.height, frame.width)
        self._depth = collections.OrderedDict((s, d) for s, d in self._depth.items() if d.shape == shape)

    def _order(self, frame: Frame) -> str:
        """step, duplicate, late, held, restart or jump: where the frame stands to the last one."""
        if self._prev is None:
            return "step"
        seq, stamp_ns = self._prev[0], self._prev[1].stamp_ns
        if frame.seq == seq and frame.stamp_ns == stamp_ns:
            return "duplicate"
        held, self._held = self._held, None
        if abs(frame.seq - seq) > RESTART_SEQS or (frame.seq <= seq and frame.stamp_ns > stamp_ns):
            if held is not None and 0 < frame.seq - held[0] <= RESTART_SEQS and frame.stamp_ns >= held[1]:
                return "restart" if frame.seq <= seq else "jump"
            self.counters.stale += held is not None
            self._held = (frame.seq, frame.stamp_ns)
            return "held"
        self.counters.stale += held is not None
        if frame.seq <= seq:
            return "late"
        if frame.stamp_ns <= stamp_ns:
            self.counters.stamp_backwards += 1
        return "step"

    def _follow_mask(self, frame: Frame) -> None:
        """Features only well inside the frame's valid pixels (see FEATURE_MARGIN_PX), once per mask."""
        if frame.valid_mask_png == self._mask_png:
            return
        self._mask_png = frame.valid_mask_png
        mask = self._valid_mask = frame.valid_mask()
        self._feature_mask = None if mask is None else inner_mask(mask, FEATURE_MARGIN_PX)
        self._apply_feature_mask()

    def _apply_feature_mask(self) -> None:
        if self._vo is not None:
            self._vo.matcher.mask = self._feature_mask
        if self._looming is not None:
            self._looming.mask = self._feature_mask
        if self.loops is not None:
            self.loops.mask = self._feature_mask

    def _published(self, T_world_cam_raw: np.ndarray) -> np.ndarray:
        """The VO's pose as published: corrected by the loop closures so far, if loops are closed."""
        return T_world_cam_raw.copy() if self.loops is None else self.loops.correction @ T_world_cam_raw

    def _not_stepped(self, frame: Frame) -> VoPose:
        assert self._vo is not None  # update_frame has set the camera up
        T = self._published(self._vo.T_world_cam)
        return VoPose(frame.seq, frame.stamp_ns, T, TrackingState.LOST, 0, self.vo_config.backend)

    def _faster_than_a_scope(self, estimate: VoEstimate, frame: Frame) -> bool:
        """A tracked step from the last frame faster than ``max_speed_mm_s``: PnP locked onto a map
        whose scale ran away (seen: 20-40 mm a frame, for 100 frames, against a true 0.5 mm), not
        the scope's motion. The frame then counts as a loss and a new map starts at the last pose.

        Only a step between two tracked frames is gated: a map's first pose comes after the frames it
        waited for parallax, and its step from the last one spans them all."""
        if self._prev is None or (self._prev[1].state, estimate.state) != BOTH_TRACKED:
            return False
        dt = max((frame.stamp_ns - self._prev[1].stamp_ns) / 1e9, MIN_STEP_S)
        assert self._prev_raw is not None  # set with every _prev
        step = float(np.linalg.norm(estimate.T_world_cam[:3, 3] - self._prev_raw[:3, 3]))
        return step > self.vo_config.max_speed_mm_s * dt

    def update_frame(self, frame: Frame) -> tuple[VoPose, Looming | None]:
        size = (frame.width, frame.height)
        if self._K is None or not np.array_equal(self._K, frame.K) or size != self._size:
            # A new camera (or the first frame): start over; a pose from another K means nothing.
            self._new_camera(frame, self._start)
            self._start = None
        self._follow_mask(frame)
        order = self._order(frame)
        if order == "duplicate":
            self.counters.duplicates += 1
            assert self._prev is not None  # a duplicate is of the last frame stepped
            return self._prev[1], None
        if order in ("late", "held"):
            self.counters.late += order == "late"
            return self._not_stepped(frame), None
        if order == "restart":  # a new run is a new fly-through: its world starts at the origin
            log.warning("vo: seq went back to %d: a new run, so the VO starts over", frame.seq)
            self.counters.restarts += 1
            self._new_camera(frame, None)
        # _new_camera has run, for this frame or an earlier one.
        assert self._vo is not None and self._looming is not None and self._K is not None
        if order == "jump":  # the last frame is from long ago: a new map (where we are) and a new pair
            self.counters.jumps += 1
            self._vo.restart_at(self._vo.T_world_cam)
            self._looming = LoomingEstimator(self._K, self.looming_config)
            self._apply_feature_mask()
            self._prev = None
            if self.loops is not None:
                self.loops.gap()
        # RANSAC draws from OpenCV's global RNG: seeding it per frame makes a replay of the same
        # frames give the same poses, whatever ran before. (The seed is a C int: seq 2**31 raised.)
        cv2.setRNGSeed(frame.seq % 2**31)
        gray = cv2.cvtColor(frame.image(), cv2.COLOR_BGR2GRAY)
        sigma = self.vo_config.contrast_sigma_px
        tracked_on = local_contrast(gray, sigma) if sigma > 0 else gray
        # The previous frame's depth at the newest: whether this frame's own map has arrived yet
        # depends on timing, and a VO that depended on it would differ between runs.
        depth_now = self._depth_at(frame.seq - 1)
        start = time.perf_counter()
        estimate = self._vo.update(tracked_on, depth_now)
        self.counters.vo_s += time.perf_counter() - start
        rigid = is_rigid(estimate.T_world_cam)  # a pose that is not is never published: VoPose refuses it
        too_fast = rigid and self._faster_than_a_scope(estimate, frame)
        if not rigid or too_fast:
            self.counters.invalid += not rigid
            self.counters.too_fast += too_fast
            good = self._prev_raw if self._prev is not None else self._vo.T_world_start
            assert good is not None  # _prev_raw is set with every _prev
            self._vo.restart_at(good)
            estimate = dataclasses.replace(
                estimate, T_world_cam=good.copy(), state=TrackingState.LOST, n_inliers=0, keyframe=False
            )
        c = self.counters
        c.frames += 1
        c.with_depth += depth_now is not None
        c.losses += estimate.state is TrackingState.LOST
        c.keyframes += estimate.keyframe
        tracking = estimate.state is TrackingState.TRACKING
        if self.loops is None:
            T_published = estimate.T_world_cam
        else:
            start = time.perf_counter()
            T_published = self.loops.correct(
                frame.seq, frame.stamp_ns / 1e9, gray, self._valid_mask, estimate.T_world_cam, tracking
            )
            c.loops_s += time.perf_counter() - start
        pose = VoPose(
            frame.seq,
            frame.stamp_ns,
            T_published,
            estimate.state,
            estimate.n_inliers,
            self.vo_config.backend,
        )

        R_cur_prev = None
        depth_prev = None
        if self._prev is not None:
            prev_seq, prev_pose = self._prev
            depth_prev = self._depth_at(prev_seq)
            if (prev_pose.state, pose.state) == BOTH_TRACKED:  # the VO's own turn, not a closure's jump
                assert self._prev_raw is not None  # set with every _prev
                R_cur_prev = estimate.T_world_cam[:3, :3].T @ self._prev_raw[:3, :3]
        start = time.perf_counter()
        same_image = sigma == self.looming_config.contrast_sigma_px
        cue = self._looming.update(
            gray,
            frame.stamp_ns / 1e9,
            depth_prev,
            R_cur_prev,
            # The VO's tracks from the frame the looming pair started at (the last one stepped).
            tracks=self._vo.matcher.last_step if same_image else None,
            contrast=tracked_on if same_image else None,
        )
        c.looming_s += time.perf_counter() - start
        self._prev = (frame.seq, pose)
        self._prev_raw = estimate.T_world_cam.copy()
        if cue is None:
            return pose, None
        speed = 0.0 if cue.speed_mm_s is None else cue.speed_mm_s
        if not all(map(math.isfinite, (cue.rho_dot_median, cue.rho_rate_median, speed))):
            c.invalid += 1
            cue = LoomingCue(0.0, 0.0, None, cue.n_features, False)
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


def is_rigid(T: np.ndarray) -> bool:
    """A finite 4x4 rigid pose, as VoPose checks it: what the VO may publish."""
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        return False
    R = T[:3, :3]
    orthonormal = np.abs(R).max() <= 1 + 1e-6 and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
    return bool(orthonormal and np.linalg.det(R) > 0)
