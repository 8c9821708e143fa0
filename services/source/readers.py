"""Where frames come from: an image folder, a video file, a camera, or an MCAP recording.

Each reader is an iterator of items that :class:`services.source.core.FrameSource`
turns into messages. Readers know nothing of Zenoh or of pacing.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from shared.errors import BronchovoError, ConfigError
from shared.image_files import image_files
from shared.messages import Stream

if TYPE_CHECKING:
    from shared.camera import Intrinsics

log = logging.getLogger(__name__)

JPEG_SUFFIXES = {".jpg", ".jpeg"}


class SourceError(BronchovoError):
    """A source that cannot be opened or read."""


@dataclasses.dataclass(frozen=True)
class CapturedImage:
    """One image from a folder, video or camera.

    ``jpeg`` holds the file's own bytes when the file is a JPEG, so that it is
    published unchanged (no second lossy encode); otherwise ``image_bgr``.
    ``media_time_s`` is the image's time on the source's own clock.
    """

    width: int
    height: int
    media_time_s: float
    image_bgr: np.ndarray | None = None
    jpeg: bytes | None = None
    name: str = ""
    truth_T_world_cam: np.ndarray | None = None  # exact pose, from the simulator only
    intrinsics: Intrinsics | None = None  # the image's own calibration, when the reader knows it


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, replayed as it was recorded."""

    stream: Stream
    payload: bytes
    log_time_ns: int


def image_folder(folder: str | Path, fps: float) -> Iterator[CapturedImage]:
    """The folder's images in name order, at media times ``index / fps``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"image folder not found: {folder}")
    return _read_images(image_files(folder), fps)


def _read_images(files: list[Path], fps: float) -> Iterator[CapturedImage]:
    for index, path in enumerate(files):
        raw = path.read_bytes()
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("skipping %s: not a readable image", path)
            continue
        height, width = image.shape[:2]
        if path.suffix.lower() in JPEG_SUFFIXES:
            yield CapturedImage(width, height, index / fps, jpeg=raw, name=path.name)
        else:
            yield CapturedImage(width, height, index / fps, image_bgr=image, name=path.name)


def _capture_frames(capture: cv2.VideoCapture, what: str, live: bool) -> Iterator[CapturedImage]:
    try:
        while True:
            ok, image = capture.read()
            if not ok:
                return
            media_time_s = time.time() if live else capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            height, width = image.shape[:2]
            yield CapturedImage(width, height, media_time_s, image_bgr=image, name=what)
    finally:
        capture.release()


def video_file(path: str | Path) -> Iterator[CapturedImage]:
    """A video's frames at the video's own timestamps."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"video file not found: {path}")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise SourceError(f"cannot open video {path}")
    return _capture_frames(capture, path.name, live=False)


CAMERA_BACKENDS = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "gstreamer": cv2.CAP_GSTREAMER,
}


@dataclasses.dataclass(frozen=True)
class CaptureOptions:
    """What to ask of a capture device; it may grant less, which is logged, not an error."""

    size: tuple[int, int] | None = None  # WxH
    fps: float | None = None
    backend: str = "any"  # any, v4l2 (Linux capture cards), ffmpeg, gstreamer


def camera(index: int, options: CaptureOptions | None = None) -> Iterator[CapturedImage]:
    """A live camera or capture card (cv2 device index); media time is the wall clock."""
    options = options or CaptureOptions()
    if options.backend not in CAMERA_BACKENDS:
        raise ConfigError(f"--backend {options.backend!r}: one of {', '.join(CAMERA_BACKENDS)}")
    capture = cv2.VideoCapture(index, CAMERA_BACKENDS[options.backend])
    if not capture.isOpened():
        raise SourceError(f"cannot open camera {index} (backend {options.backend})")
    if options.size is not None:
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, options.size[0])
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, options.size[1])
    if options.fps is not None:
        capture.set(cv2.CAP_PROP_FPS, options.fps)
    got = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    got_fps = capture.get(cv2.CAP_PROP_FPS)
    if options.size is not None and got != options.size:
        log.warning("camera %d: asked for %dx%d, the device gives %dx%d", index, *options.size, *got)
    if options.fps is not None and got_fps and abs(got_fps - options.fps) > 0.5:
        log.warning("camera %d: asked for %.1f fps, the device gives %.1f", index, options.fps, got_fps)
    log.info("camera %d: %dx%d at %.1f fps (%s)", index, *got, got_fps or 0.0, options.backend)
    return _capture_frames(capture, f"camera{index}", live=True)


def simulation(
    seed: int, duration_s: float, fps: float, size: tuple[int, int], randomize: bool, ray_stride: int = 1
) -> Iterator[CapturedImage]:
    """A simulated fly-through: each frame with its exact pose and the simulator's intrinsics."""
    from sim.simulation import SimConfig, Simulation

    sim = Simulation(
        SimConfig(
            seed=seed,
            duration_s=duration_s,
            fps=fps,
            width=size[0],
            height=size[1],
            randomize=randomize,
            ray_stride=ray_stride,
        )
    )
    return (
        CapturedImage(
            size[0],
            size[1],
            f.t_s,
            image_bgr=f.image_bgr,
            name=f"sim{seed}",
            truth_T_world_cam=f.T_world_cam,
            intrinsics=sim.intrinsics,
        )
        for f in sim.frames()
    )


def mcap_recording(path: str | Path, streams: tuple[Stream, ...]) -> Iterator[RecordedMessage]:
    """The recording's messages on ``streams``, in file order, as recorded."""
    from shared.recording import iter_recorded

    if not Path(path).is_file():
        raise ConfigError(f"recording not found: {path}")
    return (
        RecordedMessage(stream, payload, log_ns)
        for _key, stream, payload, log_ns, _pub_ns in iter_recorded(path)
        if stream in streams
    )
