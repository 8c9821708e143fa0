"""The depth service: frames in, depth maps out; lumens of the same frame in, headings out."""

from __future__ import annotations

import threading

from services.depth.core import DepthCore
from shared.bus import Bus
from shared.messages import Stream


def run(bus: Bus, core: DepthCore, stop: threading.Event) -> None:
    frames = bus.subscribe(Stream.FRAME)
    lumens = bus.subscribe(Stream.LUMENS)
    bus.stats.attach("join", core.counters)
    bus.announce()
    while not stop.is_set():
        # Lumens first: they are small and may complete a join with a depth already computed.
        while (item := lumens.pop()) is not None:
            tracks = bus.decode(Stream.LUMENS, item)
            if tracks is None:
                continue
            with bus.guard(Stream.LUMENS, tracks.seq):
                if (heading := core.update_lumens(tracks)) is not None:
                    bus.publish(Stream.HEADING, heading)
        item = frames.pop()
        if item is None:
            bus.wait(0.1)  # sleep only when there is nothing left to do
            continue
        frame = bus.decode_frame(item)
        if frame is None:
            continue
        with bus.guard(Stream.FRAME, frame.seq):
            depth, heading = core.update_frame(frame)
            bus.publish(Stream.DEPTH, depth)
            if heading is not None:
                bus.publish(Stream.HEADING, heading)
