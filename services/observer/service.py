"""The observer service: `vo`, `heading` and `looming` in, fused `state` out, served over REST and Zenoh."""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

from services.observer.api import TrajectoryLog, live_status
from services.observer.checkpoint import CheckpointWriter
from services.observer.core import ObserverCore
from shared.bus import Bus
from shared.errors import ConfigError
from shared.messages import Message, Stream
from shared.streams import displays_of, inputs_of

log = logging.getLogger(__name__)

INPUT_STREAMS = inputs_of("observer")
POLL_S = 0.02  # how often join timeouts are checked when nothing arrives
REST_START_TIMEOUT_S = 10.0


def health_report(
    bus: Bus, core: ObserverCore, trajectory: TrajectoryLog, writer: CheckpointWriter | None = None
) -> dict:
    latest = core.latest
    status = "initializing"
    if latest is not None:
        c = core.config
        status = live_status(
            latest.status, trajectory.seconds_since_update(), c.stale_after_s, c.lost_after_s
        ).value
    return {
        "observer": {
            "status": status,
            "join": vars(core.counters).copy(),
            "checkpoint": {
                "path": None if writer is None else str(writer.path),
                "resumed": core.resumed,
                "write_errors": 0 if writer is None else writer.errors,
            },
        },
        "services": bus.cluster_health(),
    }


class Viewer(Protocol):
    """A display of the streams (the live page's feed, Foxglove live): given what it names, nothing
    it does reaches the estimate."""

    NAME: str  # its counters' name in /health
    STREAMS: tuple[Stream, ...]
    counters: object

    def update(self, message: Message) -> None: ...


def run(
    bus: Bus,
    core: ObserverCore,
    trajectory: TrajectoryLog,
    stop: threading.Event,
    checkpoint: CheckpointWriter | None = None,
    viewers: tuple[Viewer, ...] = (),
) -> None:
    wanted = {stream for viewer in viewers for stream in viewer.STREAMS}
    if unlisted := wanted - set(displays_of("observer")):
        raise ValueError(f"the stream table gives the observer no {sorted(unlisted)}")
    inboxes = {stream: bus.subscribe(stream) for stream in INPUT_STREAMS}
    # The observer's own output reaches the viewers as it is published, not over the bus.
    extra = sorted(wanted - set(inboxes) - {Stream.STATE}, key=lambda s: s.value)
    inboxes |= {stream: bus.subscribe(stream) for stream in extra}
    by_stream = {stream: [v for v in viewers if stream in v.STREAMS] for stream in (*inboxes, Stream.STATE)}
    bus.serve_latest(Stream.STATE, trajectory.latest)
    bus.stats.attach("join", core.counters)
    for viewer in viewers:
        bus.stats.attach(viewer.NAME, viewer.counters)
    bus.announce()

    def publish(states) -> None:
        publish_states(bus, trajectory, states, by_stream[Stream.STATE])

    while not stop.is_set():
        busy = False
        for stream, inbox in inboxes.items():
            while (item := inbox.pop()) is not None:
                busy = True
                message = bus.decode(stream, item)  # a JPEG frame's image is not decoded here
                if message is not None:
                    with bus.guard(stream, message.seq):
                        if stream in INPUT_STREAMS:
                            publish(core.update(message))
                        _show(by_stream[stream], message)
        publish(core.poll())
        if checkpoint is not None:
            checkpoint.maybe_write(core)
        if not busy:
            bus.wait(POLL_S)


def publish_states(bus: Bus, trajectory: TrajectoryLog, states, viewers: list[Viewer] | None = None) -> None:
    """Each fused state into the trajectory the REST API serves, onto the bus, and to the displays."""
    for state in states:
        trajectory.append(state)
        bus.publish(Stream.STATE, state)
        _show(viewers or [], state)


def _show(viewers: list[Viewer], message: Message) -> None:
    for viewer in viewers:
        try:
            viewer.update(message)
        except Exception:  # a display must never cost the estimate
            log.warning("observer: %s could not show %s %d", type(viewer).__name__,
                        message.STREAM.value, message.seq, exc_info=True)  # fmt: skip


class RestServer:
    """uvicorn in a thread of the observer process, stopped with the service."""

    def __init__(self, app, host: str, port: int) -> None:
        import uvicorn

        # A live page's WebSocket stays open while the page does: past this, uvicorn's shutdown
        # closes what is still open instead of waiting for it (the launcher kills at 5 s).
        config = uvicorn.Config(
            app, host=host, port=port, log_level="warning", access_log=False, timeout_graceful_shutdown=1
        )
        self.server = uvicorn.Server(config)
        self.address = f"http://{host}:{port}"
        self.thread = threading.Thread(target=self.server.run, name="rest", daemon=True)

    def __enter__(self) -> RestServer:
        self.thread.start()
        deadline = time.monotonic() + REST_START_TIMEOUT_S
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise ConfigError(f"REST server could not listen on {self.address} (port in use?)")
            time.sleep(0.02)
        log.info("observer REST on %s (OpenAPI at %s/openapi.json)", self.address, self.address)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(5.0)
