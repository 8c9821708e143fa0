"""The detector service: frames in, tracked lumens out."""

from __future__ import annotations

import logging
import threading

from services.detector.core import DetectorCore
from shared.bus import Bus
from shared.errors import MessageError
from shared.messages import Stream

log = logging.getLogger(__name__)


def run(bus: Bus, core: DetectorCore, stop: threading.Event) -> None:
    frames = bus.subscribe(Stream.FRAME)
    bus.announce()
    while not stop.is_set():
        item = frames.get(0.1)
        if item is None:
            continue
        frame = bus.decode(Stream.FRAME, item)
        if frame is None:
            continue
        try:
            tracks = core.update(frame)
        except MessageError as exc:  # a JPEG that does not decode
            bus.stats.decode_error(Stream.FRAME.value)
            log.warning("detector: dropped frame %d: %s", frame.seq, exc)
            continue
        bus.publish(Stream.LUMENS, tracks)
