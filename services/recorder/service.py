"""The recorder service: every stream of the scope into MCAP."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import logging
import os
import subprocess
import threading
import time
from pathlib import Path

from services.recorder.writer import RecordingOptions, RecordingWriter
from shared.bus import Bus
from shared.foxglove_views import FoxgloveView

log = logging.getLogger(__name__)

VERSIONED_PACKAGES = (
    "bronchovo",
    "eclipse-zenoh",
    "mcap",
    "msgpack",
    "numpy",
    "opencv-python-headless",
    "torch",
    "ultralytics",
)


@dataclasses.dataclass(frozen=True)
class RecorderConfig:
    out: str
    options: RecordingOptions = RecordingOptions()
    queue: int = 256  # messages held while the disk is slow; more are counted as dropped
    poll_s: float = 0.05
    settings: dict = dataclasses.field(default_factory=dict)  # recorded as file metadata
    foxglove: bool = True  # also write the Foxglove views (shared/foxglove_views.py)


def package_versions() -> dict[str, str]:
    versions = {}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_revision() -> str:
    """The checkout's revision; in an image, which has no .git, the one it was built from."""
    if os.environ.get("BRONCHOVO_REVISION"):
        return os.environ["BRONCHOVO_REVISION"]
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=40"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def recording_metadata(config: RecorderConfig) -> dict[str, str]:
    return {
        "config": json.dumps(config.settings, sort_keys=True, default=str),
        "versions": json.dumps(package_versions(), sort_keys=True),
        "git_revision": git_revision(),
    }


def run(bus: Bus, config: RecorderConfig, stop: threading.Event, airway=None) -> None:
    """Record every stream; with ``airway`` (an AirwayMap), the Foxglove views draw it first."""
    writer = RecordingWriter(config.out, recording_metadata(config), config.options)
    foxglove = FoxgloveView(airway) if config.foxglove else None
    scene = foxglove.airway_scene(time.time_ns()) if foxglove else None
    if scene is not None:
        writer.write_foxglove(scene, time.time_ns(), time.time_ns())
    inbox = bus.subscribe_everything(config.queue)
    bus.announce()

    def record(item) -> None:
        stream = bus.keys.stream_of(item.key)
        if stream is None:
            return  # alive tokens and stats replies arrive by other means; anything else is foreign
        message = bus.decode(stream, item)
        if message is not None:
            writer.write(item.key, stream, item.payload, item.recv_ns, message.stamp_ns)
            try:
                views = foxglove.convert(message) if foxglove else ()
            except Exception:  # a view is a convenience: it must never cost the raw recording
                log.warning("recorder: no Foxglove view of %s %d", stream.value, message.seq, exc_info=True)
                views = ()
            for view in views:
                writer.write_foxglove(view, item.recv_ns, message.stamp_ns)

    try:
        while not stop.is_set():
            item = inbox.get(config.poll_s)
            if item is not None:
                record(item)
            writer.tick()
        while (item := inbox.pop()) is not None:  # drain what arrived before the stop
            record(item)
    finally:
        writer.close()
        bus.sync_dropped()
        log.info("recorder: %d messages in %s", writer.messages_written, ", ".join(map(str, writer.files)))
