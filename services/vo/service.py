"""The VO service: frames in, `vo` poses and `looming` cues out; depth maps in, to scale both."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import cv2
import numpy as np

from services.vo.core import VoCore
from shared.bus import Bus
from shared.messages import ObserverStatus, Stream

log = logging.getLogger(__name__)


# A fused state older than this is another run's, not the one this VO is rejoining.
RESUME_WITHIN_S = 10.0


def resume_from_fused_pose(bus: Bus, core: VoCore) -> None:
    """After a restart, go on in the world frame the old VO left: start at the observer's fused pose.

    A VO that started again at the origin would drag the fused position back to it (seen: 45 mm in
    a second). At a cold start nobody answers, or only with an old state, and the VO starts at the
    paper's origin as usual.
    """
    state = bus.query_latest(Stream.STATE, timeout=1.0)
    if state is None:
        return
    age_s = (time.time_ns() - state.stamp_ns) / 1e9
    if abs(age_s) > RESUME_WITHIN_S or state.status is ObserverStatus.INITIALIZING:
        log.info("vo: the fused state (seq %d, %.1f s old, %s) is not this run's; starting at the origin",
                 state.seq, age_s, state.status.value)  # fmt: skip
        return
    core.start_from(state.T_world_cam())
    log.warning("vo: resuming from the fused pose of frame %d at %s mm", state.seq, np.round(state.p_hat, 1))


def run(bus: Bus, core: VoCore, stop: threading.Event) -> None:
    frames = bus.subscribe(Stream.FRAME)
    depths = bus.subscribe(Stream.DEPTH)
    resume_from_fused_pose(bus, core)
    bus.stats.attach("vo", core.counters)
    if core.loop_config is not None:
        # The closer is made with the first frame (it needs K), and made again at a restart.
        bus.stats.attach("loops", lambda: dataclasses.asdict(core.loops.counters) if core.loops else {})
    bus.announce()
    while not stop.is_set():
        while (item := depths.pop()) is not None:
            if (depth := bus.decode(Stream.DEPTH, item)) is not None:
                with bus.guard(Stream.DEPTH, depth.seq):
                    core.update_depth(depth)
        item = frames.pop()
        if item is None:
            bus.wait(0.1)  # sleep only when there is nothing left to do
            continue
        frame = bus.decode_frame(item)
        if frame is None:
            continue
        with bus.guard(Stream.FRAME, frame.seq):
            try:
                pose, looming = core.update_frame(frame)
            except cv2.error:
                # OpenCV refused this frame's geometry: the next frame starts a new map, at the pose
                # the VO had reached (not the origin), and the guard counts and logs the failure.
                core.restart_here()
                raise
            bus.publish(Stream.VO, pose)
            if looming is not None:
                bus.publish(Stream.LOOMING, looming)
