"""Turning what a reader yields into messages, with ground truth joined by time."""

from __future__ import annotations

import dataclasses
import time

from services.source.readers import CapturedImage, RecordedMessage
from shared.camera import Intrinsics, resolve_intrinsics
from shared.messages import Frame, FrameEncoding, Message, Stream, TruthPose, TruthSource
from shared.trajectory import Trajectory

# Truth is recorded within a few frames of its frame; older stamps can be forgotten.
RESTAMP_MEMORY = 1024


@dataclasses.dataclass(frozen=True)
class FrameSourceConfig:
    intrinsics_path: str | None = None
    encoding: FrameEncoding = FrameEncoding.BGR8
    truth: Trajectory | None = None  # an EM tracker's poses, on the source's media clock
    truth_offset_s: float = 0.0  # added to a frame's media time to get the truth's time
    restamp: bool = False  # replay: give recorded frames a fresh stamp_ns (for live latency)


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
        self._intrinsics: Intrinsics | None = None
        self._restamped: dict[int, int] = {}  # recorded seq -> new stamp, joins truth to frames

    def _K(self, width: int, height: int):
        if self._intrinsics is None or (self._intrinsics.width, self._intrinsics.height) != (width, height):
            self._intrinsics = resolve_intrinsics(self.config.intrinsics_path, width, height)
        return self._intrinsics.K

    def update(self, item: CapturedImage | RecordedMessage) -> list[tuple[Stream, bytes]]:
        if isinstance(item, RecordedMessage):
            return self._replay(item)
        return [(m.STREAM, m.to_msgpack()) for m in self._capture(item)]

    def _capture(self, item: CapturedImage) -> list[Message]:
        seq, stamp_ns = self.seq, self.clock_ns()
        self.seq += 1
        K = item.intrinsics.K if item.intrinsics is not None else self._K(item.width, item.height)
        if item.jpeg is not None:
            frame = Frame(seq, stamp_ns, item.width, item.height, FrameEncoding.JPEG, item.jpeg, K)
        else:
            frame = Frame.from_image(
                item.image_bgr, seq=seq, stamp_ns=stamp_ns, K=K, encoding=self.config.encoding
            )
        out: list[Message] = [frame]
        if item.truth_T_world_cam is not None:
            out.append(TruthPose(seq, stamp_ns, item.truth_T_world_cam, TruthSource.SIM))
        elif self.config.truth is not None:
            T = self.config.truth.at(item.media_time_s + self.config.truth_offset_s)
            if T is not None:
                out.append(TruthPose(seq, stamp_ns, T, TruthSource.EM))
        return out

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
