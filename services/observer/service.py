"""The observer service: `vo`, `heading` and `looming` in, fused `state` out, served over REST and Zenoh."""

from __future__ import annotations

import logging
import threading
import time

from services.observer.checkpoint import CheckpointWriter
from services.observer.core import ObserverCore, TrajectoryLog, live_status
from services.observer.live import LiveFeed
from shared.bus import Bus
from shared.errors import ConfigError
from shared.messages import Stream

log = logging.getLogger(__name__)

INPUT_STREAMS = (Stream.VO, Stream.HEADING, Stream.LOOMING)
LIVE_STREAMS = (Stream.FRAME, Stream.LUMENS)  # what only the live page needs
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


def run(
    bus: Bus,
    core: ObserverCore,
    trajectory: TrajectoryLog,
    stop: threading.Event,
    checkpoint: CheckpointWriter | None = None,
    live: LiveFeed | None = None,
) -> None:
    inboxes = {stream: bus.subscribe(stream) for stream in INPUT_STREAMS}
    live_inboxes = {stream: bus.subscribe(stream) for stream in LIVE_STREAMS} if live else {}
    bus.serve_latest(Stream.STATE, trajectory.latest)
    bus.stats.attach("join", core.counters)
    if live is not None:
        bus.stats.attach("live", live.counters)
    bus.announce()
    while not stop.is_set():
        busy = False
        for stream, inbox in inboxes.items():
            while (item := inbox.pop()) is not None:
                busy = True
                message = bus.decode(stream, item)
                if message is not None:
                    with bus.guard(stream, message.seq):
                        _publish(bus, trajectory, core.update(message), live)
                        if live is not None and stream is Stream.HEADING:
                            live.update_heading(message)
        for stream, inbox in live_inboxes.items():
            while (item := inbox.pop()) is not None:
                busy = True
                message = bus.decode(stream, item)  # a JPEG frame is passed on undecoded
                if message is not None:
                    with bus.guard(stream, message.seq):
                        live.update(message)
        _publish(bus, trajectory, core.poll(), live)
        if checkpoint is not None:
            checkpoint.maybe_write(core)
        if not busy:
            bus.wait(POLL_S)


def _publish(bus: Bus, trajectory: TrajectoryLog, states, live: LiveFeed | None = None) -> None:
    for state in states:
        trajectory.append(state)
        bus.publish(Stream.STATE, state)
        if live is not None:
            live.update_state(state)


class RestServer:
    """uvicorn in a thread of the observer process, stopped with the service."""

    def __init__(self, app, host: str, port: int) -> None:
        import uvicorn

        config = uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False)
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
