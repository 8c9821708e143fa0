"""Foxglove live: the recordings' Foxglove views (shared/foxglove_views.py), served as they
happen by foxglove-sdk's WebSocket server, so that a Foxglove user sees in a running procedure what
they see in a recording, on the same topics and schemas (docs/foxglove_layout.json lays them out).

Display only: the truth is shown when a source publishes it (the simulator), and goes nowhere else.
"""

from __future__ import annotations

import dataclasses
import time

import foxglove

from shared.errors import ConfigError
from shared.foxglove_views import FoxgloveMessage, FoxgloveView
from shared.messages import Message, Stream

STREAMS = (Stream.FRAME, Stream.LUMENS, Stream.HEADING, Stream.VO, Stream.STATE, Stream.TRUTH)
BACKLOG = 64  # messages per client: about two seconds of every topic at 10 fps
SCENE_EVERY_S = 5.0


@dataclasses.dataclass
class FoxgloveCounters:
    logged: int = 0  # Foxglove messages logged (each goes to every subscribed client)
    channels: int = 0


class FoxgloveLive:
    """``update(message)`` logs its Foxglove views on the live server; ``close()`` stops it.

    The server keeps at most ``BACKLOG`` messages per client and drops the oldest beyond it: a slow
    client sees gaps, never a stall of the observer. The airway map's scene is logged again every
    ``SCENE_EVERY_S``, so that a client that connects later gets it too.
    """

    NAME = "foxglove"
    STREAMS = STREAMS

    def __init__(self, host: str, port: int, airway=None) -> None:
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="bronchovo", host=host, port=port, context=self.context, message_backlog_size=BACKLOG
            )
        except Exception as exc:  # the SDK raises its own error type for a port it cannot bind
            raise ConfigError(f"--foxglove-port {port} on {host} cannot be used: {exc}") from None
        self.port = self.server.port
        self.view = FoxgloveView(airway)
        self.counters = FoxgloveCounters()
        self._channels: dict[str, foxglove.Channel] = {}
        self._scene_at = float("-inf")

    def update(self, message: Message) -> None:
        now = time.monotonic()
        if now - self._scene_at >= SCENE_EVERY_S:
            self._scene_at = now
            scene = self.view.airway_scene(message.stamp_ns)
            if scene is not None:
                self._log(scene, message.stamp_ns)
        for view in self.view.convert(message):
            self._log(view, message.stamp_ns)

    def _log(self, view: FoxgloveMessage, stamp_ns: int) -> None:
        channel = self._channels.get(view.topic)
        if channel is None:
            channel = foxglove.Channel(
                view.topic, schema=view.schema, message_encoding="protobuf", context=self.context
            )
            self._channels[view.topic] = channel
            self.counters.channels = len(self._channels)
        channel.log(view.payload, log_time=stamp_ns)
        self.counters.logged += 1

    def close(self) -> None:
        self.server.stop()
