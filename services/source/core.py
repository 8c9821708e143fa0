"""Turning what a reader yields into messages, with ground truth joined by time."""

from __future__ import annotations

import dataclasses
import logging
import time

import cv2
import numpy as np

from services.source.frame_prep import FramePrep, FramePrepConfig, PreparedImage
from services.source.readers import CapturedImage, RecordedMessage
from shared.camera import DEFAULT_FX_PER_WIDTH, Intrinsics
from shared.messages import (
    Frame,
    FrameEncoding,
    Message,
    Stream,
    TruthPose,
    TruthSource,
    encode_mask_png,
)
from shared.trajectory import Trajectory

log = logging.getLogger(__name__)

# Truth is recorded within a few frames of its frame; older stamps can be forgotten.
RESTAMP_MEMORY = 1024


@dataclasses.dataclass(frozen=True)
class FrameSourceConfig:
    intrinsics_path: str | None = None
    encoding: FrameEncoding = FrameEncoding.BGR8
    truth: Trajectory | None = None  # an EM tracker's poses, on the source's media clock
    truth_offset_s: float = 0.0  # added to a frame's media time to get the truth's time
    restamp: bool = False  # replay: give recorded frames a fresh stamp_ns (for live latency)
    prep: FramePrepConfig = FramePrepConfig()  # roi, deinterlacing, field of view, overlays


class FrameSource:
    """One ``update(item) -> [(stream, payload)]`` per item a reader yields.

    Captured images become Frames numbered from 0 and stamped with the wall
    clock at capture, so downstream latency is real. Recorded messages are
    passed on byte for byte, unless ``restamp`` asks for new stamps.
    """

    def __init__(self, config: FrameSourceConfig, clock_ns=time.time_ns) -> None:
        self.config = config
        self.clock_ns = clock_ns
        self.seq = 0
        self.prep = FramePrep(config.prep)
        self._intrinsics: Intrinsics | None = None
        self._warned_default = False
        self._mask_png: tuple[int, bytes | None] = (0, None)  # (mask version, its PNG)
        self._restamped: dict[int, int] = {}  # recorded seq -> new stamp, joins truth to frames

    def _calibration(self, width: int, height: int) -> Intrinsics | None:
        """The user's calibration at this size (after --roi), or None for a typical scope's."""
        path = self.config.intrinsics_path
        if not path:
            if not self._warned_default:
                log.warning(
                    "no --intrinsics given: assuming fx = fy = %.3f * the image's width, centred",
                    DEFAULT_FX_PER_WIDTH,
                )
                self._warned_default = True
            return None
        if self._intrinsics is None or (self._intrinsics.width, self._intrinsics.height) != (width, height):
            loaded = Intrinsics.load(path)
            same = (loaded.width, loaded.height) == (width, height)
            self._intrinsics = loaded if same else loaded.scaled_to(width, height)
        return self._intrinsics

    def update(self, item: CapturedImage | RecordedMessage) -> list[tuple[Stream, bytes]]:
        if isinstance(item, RecordedMessage):
            return self._replay(item)
        return [(m.STREAM, m.to_msgpack()) for m in self._capture(item)]

    def prime(self, items: list[CapturedImage]) -> None:
        """Look at a file's first images before any is published (FramePrep.prime)."""
        images = [i.image_bgr if i.image_bgr is not None else _decode(i) for i in items]
        if images:
            roi = self.config.prep.roi_xywh
            height, width = images[0].shape[:2]
            size = (roi[2], roi[3]) if roi else (width, height)
            self.prep.prime(images, self._calibration(*size))

    def finish(self) -> list[tuple[Stream, bytes]]:
        """Frames the field-of-view search still holds when the reader ends."""
        return [(m.STREAM, m.to_msgpack()) for t, p in self.prep.flush() for m in self._messages(t, p)]

    def _capture(self, item: CapturedImage) -> list[Message]:
        stamp_ns = self.clock_ns()  # at capture: a frame held for the field of view keeps its time
        roi = self.config.prep.roi_xywh
        width, height = (roi[2], roi[3]) if roi else (item.width, item.height)
        intr = item.intrinsics if item.intrinsics is not None else self._calibration(width, height)
        if self.config.prep.is_identity and (intr is None or not any(intr.dist)):
            # Nothing to do to the image: published as captured (a JPEG file byte for byte).
            K = (intr or Intrinsics.default_for(item.width, item.height)).K
            return self._messages((item, stamp_ns), None, K)
        image = item.image_bgr if item.image_bgr is not None else _decode(item)
        out: list[Message] = []
        for token, prepared in self.prep.update(image, intr, (item, stamp_ns)):
            out += self._messages(token, prepared)
        return out

    def _messages(
        self, token: tuple[CapturedImage, int], prepared: PreparedImage | None, K: np.ndarray | None = None
    ) -> list[Message]:
        item, stamp_ns = token
        seq = self.seq
        self.seq += 1
        if prepared is not None and prepared.unchanged and prepared.mask is None:
            K = prepared.intrinsics.K  # nothing was done to it: published as captured
            prepared = None
        if prepared is None:
            assert K is not None  # the caller's, or the unchanged image's just above
            if item.jpeg is not None:
                frame = Frame(seq, stamp_ns, item.width, item.height, FrameEncoding.JPEG, item.jpeg, K)
            else:
                assert item.image_bgr is not None  # a CapturedImage holds its JPEG or its image
                frame = Frame.from_image(
                    item.image_bgr, seq=seq, stamp_ns=stamp_ns, K=K, encoding=self.config.encoding
                )
        else:
            frame = Frame.from_image(
                prepared.image_bgr,
                seq=seq,
                stamp_ns=stamp_ns,
                K=prepared.intrinsics.K,
                encoding=self.config.encoding,
                # Frame.from_image takes the crop as an array (it makes one of it anyway).
                roi_xywh=None if prepared.roi_xywh is None else np.asarray(prepared.roi_xywh, np.int64),
                valid_mask_png=self._encoded_mask(prepared),
            )
        out: list[Message] = [frame]
        if item.truth_T_world_cam is not None:
            out.append(TruthPose(seq, stamp_ns, item.truth_T_world_cam, TruthSource.SIM))
        elif self.config.truth is not None:
            T = self.config.truth.at(item.media_time_s + self.config.truth_offset_s)
            if T is not None:
                out.append(TruthPose(seq, stamp_ns, T, TruthSource.EM))
        return out

    def _encoded_mask(self, prepared: PreparedImage) -> bytes | None:
        version, png = self._mask_png
        if version != prepared.mask_version:
            png = None if prepared.mask is None else encode_mask_png(prepared.mask)
            self._mask_png = (prepared.mask_version, png)
        return png

    def _replay(self, item: RecordedMessage) -> list[tuple[Stream, bytes]]:
        if not self.config.restamp:
            return [(item.stream, item.payload)]
        message = (Frame if item.stream is Stream.FRAME else TruthPose).from_msgpack(item.payload)
        if item.stream is Stream.FRAME:
            stamp_ns = self._restamped[message.seq] = self.clock_ns()
            if len(self._restamped) > RESTAMP_MEMORY:
                del self._restamped[next(iter(self._restamped))]
        else:
            stamp_ns = self._restamped.get(message.seq)
            if stamp_ns is None:
                return []  # truth recorded before its frame; it has no new stamp to join
        return [(item.stream, dataclasses.replace(message, stamp_ns=stamp_ns).to_msgpack())]


def _decode(item: CapturedImage) -> np.ndarray:
    assert item.jpeg is not None  # called for an image read as its JPEG's bytes
    image = cv2.imdecode(np.frombuffer(item.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if image is None:  # the reader decoded it once already; a file changed under us
        raise ValueError(f"{item.name}: no longer decodes")
    return image
