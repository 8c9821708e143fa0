"""The detector service: frames in, tracked lumens out."""

from __future__ import annotations

import threading

from services.detector.core import DetectorCore
from shared.bus import Bus
from shared.messages import Stream


def run(bus: Bus, core: DetectorCore, stop: threading.Event) -> None:
    frames = bus.subscribe(Stream.FRAME)
    bus.announce()
    while not stop.is_set():
        item = frames.get(0.1)
        if item is None:
            continue
        frame = bus.decode_frame(item)
        if frame is not None:
            with bus.guard(Stream.FRAME, frame.seq):
                bus.publish(Stream.LUMENS, core.update(frame))
