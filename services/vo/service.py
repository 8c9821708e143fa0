"""The VO service: frames in, `vo` poses and `looming` cues out; depth maps in, to scale both."""

from __future__ import annotations

import logging
import threading

import cv2

from services.vo.core import VoCore
from shared.bus import Bus
from shared.messages import Stream

log = logging.getLogger(__name__)


def run(bus: Bus, core: VoCore, stop: threading.Event) -> None:
    frames = bus.subscribe(Stream.FRAME)
    depths = bus.subscribe(Stream.DEPTH)
    bus.announce()
    while not stop.is_set():
        while (item := depths.pop()) is not None:
            if (depth := bus.decode(Stream.DEPTH, item)) is not None:
                core.update_depth(depth)
        item = frames.pop()
        if item is None:
            bus.wait(0.1)  # sleep only when there is nothing left to do
            continue
        frame = bus.decode_frame(item)
        if frame is None:
            continue
        try:
            pose, looming = core.update_frame(frame)
        except cv2.error as exc:  # e.g. a frame of another size with the same K: start the VO over
            log.warning("vo: frame %d broke the VO (%s); restarting it", frame.seq, exc)
            bus.stats.decode_error(Stream.FRAME.value)
            core.reset()
            continue
        bus.publish(Stream.VO, pose)
        if looming is not None:
            bus.publish(Stream.LOOMING, looming)
