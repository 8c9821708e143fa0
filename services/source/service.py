"""The source service: a reader, a pacer and a FrameSource, publishing frames (and truth)."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import threading
from collections.abc import Iterator

from services.source import readers
from services.source.core import FrameSource, FrameSourceConfig
from services.source.pacing import Pacer, Rate
from shared.bus import Bus
from shared.camera import check_ray_stride
from shared.errors import ConfigError, MessageError
from shared.messages import Stream

log = logging.getLogger(__name__)

# An image folder has no timing of its own; it plays at the paper's rate.
IMAGE_FOLDER_FPS = 10.0
SPEC_HELP = "sim:SEED | images:DIR | video:FILE | camera:INDEX | mcap:FILE"


@dataclasses.dataclass(frozen=True)
class SimSourceOptions:
    duration_s: float = 60.0
    fps: float = 10.0
    size: tuple[int, int] = (256, 256)
    randomize: bool = False
    # 2 casts a quarter of the rays, for a live simulator at a camera's rate beside the pipeline; its
    # frames lose the texture's finest detail, which the VO tracks (sim.render.Renderer's ray_stride and
    # docs/decisions.md), so the exact render stays the default.
    ray_stride: int = 1

    def __post_init__(self) -> None:
        check_ray_stride(self.ray_stride, *self.size)  # now, not once the simulator is built


@dataclasses.dataclass(frozen=True)
class SourceConfig:
    spec: str
    rate: Rate = Rate("orig")
    loop: bool = False
    max_frames: int | None = None
    frame_source: FrameSourceConfig = FrameSourceConfig()
    replay_streams: tuple[Stream, ...] = (Stream.FRAME, Stream.TRUTH)
    sim: SimSourceOptions = SimSourceOptions()
    capture: readers.CaptureOptions = readers.CaptureOptions()
    wait_for: tuple[str, ...] = ()  # services whose liveliness must be seen before publishing
    wait_timeout_s: float = 10.0
    linger_s: float = 0.5  # after the last frame, so the transport can deliver it


def parse_spec(spec: str) -> tuple[str, str | int]:
    """``KIND:ARG`` -> (kind, arg), the seed or camera index as an int; a ConfigError otherwise."""
    kind, sep, arg = spec.partition(":")
    if not sep or not arg:
        raise ConfigError(f"--source {spec!r}: expected {SPEC_HELP}")
    if kind not in ("sim", "images", "video", "camera", "mcap"):
        raise ConfigError(f"--source {spec!r}: unknown kind {kind!r}; expected {SPEC_HELP}")
    if kind in ("sim", "camera"):
        try:
            return kind, int(arg)
        except ValueError:
            what = "the simulator seed" if kind == "sim" else "camera index"
            raise ConfigError(f"--source {spec!r}: {what} must be an integer") from None
    return kind, arg


def check_spec(spec: str) -> None:
    """What can be checked of a spec before anything starts: its form, and that its file or folder
    is there and readable. A camera or the simulator is opened only by the run itself (grabbing the
    device, or building the airway, is the slow part of starting)."""
    kind, _arg = parse_spec(spec)
    if kind in ("images", "video", "mcap"):
        reader = open_reader(spec, Rate("orig"), (Stream.FRAME,))
        close = getattr(reader, "close", None)
        if close is not None:
            close()


def open_reader(
    spec: str,
    rate: Rate,
    replay_streams: tuple[Stream, ...],
    sim: SimSourceOptions = SimSourceOptions(),
    capture: readers.CaptureOptions | None = None,
) -> Iterator:
    kind, arg = parse_spec(spec)
    if isinstance(arg, int):  # parse_spec's seed of sim or index of camera
        if kind == "sim":
            return readers.simulation(arg, sim.duration_s, sim.fps, sim.size, sim.randomize, sim.ray_stride)
        return readers.camera(arg, capture or readers.CaptureOptions())
    if kind == "images":
        return readers.image_folder(arg, rate.fps if rate.mode == "fixed" else IMAGE_FOLDER_FPS)
    if kind == "video":
        return readers.video_file(arg)
    return readers.mcap_recording(arg, replay_streams)


def default_fov(spec: str) -> str:
    """``auto`` for what comes through a video processor (images, video, camera); ``none`` for the
    simulator's own frames and for a recording (replayed as it was recorded)."""
    kind, _arg = parse_spec(spec)
    return "auto" if kind in ("images", "video", "camera") else "none"


def _read_ahead(reader: Iterator, core: FrameSource, config: SourceConfig) -> Iterator:
    """For a file under --fov auto: its first frames, looked at before any is published, then all of
    them in order (a camera's cannot be: the source holds those instead; see frame_prep)."""
    prep = config.frame_source.prep
    if prep.fov != "auto" or parse_spec(config.spec)[0] not in ("images", "video"):
        return reader
    head = list(itertools.islice(reader, prep.warmup_frames))
    core.prime(head)
    return itertools.chain(head, reader)


def _media_time(item) -> float:
    if isinstance(item, readers.RecordedMessage):
        return item.log_time_ns / 1e9
    return item.media_time_s


SUBSCRIBER_SETTLE_S = 0.5


def run(bus: Bus, config: SourceConfig, stop: threading.Event) -> None:
    # Open first, so that a bad path fails before we wait on anyone.
    reader = open_reader(config.spec, config.rate, config.replay_streams, config.sim, config.capture)
    if config.rate.mode == "max":
        for stream in (Stream.FRAME, Stream.TRUTH):
            bus.make_lossless(stream)
    bus.prepare((Stream.FRAME, Stream.TRUTH))
    bus.announce()
    if config.wait_for:
        missing = bus.wait_for(config.wait_for, config.wait_timeout_s, stop)
        if missing:
            log.warning("source: starting without %s (not seen in %.0f s)", missing, config.wait_timeout_s)
        # A liveliness token says a peer is up, not that every route to its subscribers is: half a
        # second, once, for them to settle before frame 0.
        stop.wait(SUBSCRIBER_SETTLE_S)
    core = FrameSource(config.frame_source)
    reader = _read_ahead(reader, core, config)
    pacer = Pacer(config.rate, stop)
    frames = 0

    def publish(outputs: list[tuple[Stream, bytes]]) -> None:
        nonlocal frames
        for stream, payload in outputs:
            full = config.max_frames is not None and frames >= config.max_frames
            if full and stream is Stream.FRAME:
                return  # (a frame's truth comes after it, and still goes out)
            bus.publish_bytes(stream, payload)
            frames += stream is Stream.FRAME

    while not stop.is_set():
        for item in reader:
            if not pacer.wait(_media_time(item)):
                return
            try:
                outputs = core.update(item)
            except MessageError as exc:  # a corrupt message in a recording
                log.warning("source: skipping a recorded message: %s", exc)
                continue
            publish(outputs)
            if config.max_frames is not None and frames >= config.max_frames:
                break
        else:
            publish(core.finish())  # frames held for the field of view when the reader ended
            if config.loop:
                reader = open_reader(
                    config.spec, config.rate, config.replay_streams, config.sim, config.capture
                )
                pacer = Pacer(config.rate, stop)
                continue
        break
    log.info("source: published %d frames from %s", frames, config.spec)
    stop.wait(config.linger_s)
