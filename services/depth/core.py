"""The depth service's pure steps: a frame gives a depth map; lumens of a seq join it into a heading."""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable

import numpy as np

from services.depth.heading import vanishing_heading
from shared.messages import DepthEncoding, DepthMap, Frame, Heading, LumenTracks

# Frames whose depth waits for its lumens (and lumens for their depth); the
# detector is at most a few frames behind, and older entries are dropped.
JOIN_WINDOW = 16


@dataclasses.dataclass
class JoinCounters:
    joined: int = 0
    lumens_without_depth: int = 0  # their frame's depth was dropped or never computed
    depth_without_lumens: int = 0


class DepthCore:
    """``update_frame(frame) -> DepthMap``; ``update_lumens(tracks) -> Heading | None``.

    A heading is the paper's join of the lumens and the depth of the *same*
    frame (by seq); whichever arrives first waits for the other.
    """

    def __init__(
        self,
        estimate_depth_mm: Callable[[np.ndarray], np.ndarray],
        encoding: DepthEncoding = DepthEncoding.FLOAT16,
    ) -> None:
        self.estimate_depth_mm = estimate_depth_mm
        self.encoding = encoding
        self._depth: collections.OrderedDict[int, tuple[np.ndarray, np.ndarray]] = collections.OrderedDict()
        self._lumens: collections.OrderedDict[int, LumenTracks] = collections.OrderedDict()
        self.counters = JoinCounters()

    def update_frame(self, frame: Frame) -> tuple[DepthMap, Heading | None]:
        depth_mm = self.estimate_depth_mm(frame.image())
        message = DepthMap.from_mm(
            depth_mm,
            seq=frame.seq,
            stamp_ns=frame.stamp_ns,
            encoding=self.encoding,
            scale_mm=1.0 if self.encoding is DepthEncoding.FLOAT16 else 0.01,
        )
        self._remember(self._depth, frame.seq, (depth_mm, frame.K), "depth_without_lumens")
        waiting = self._lumens.pop(frame.seq, None)
        return message, (self._join(waiting) if waiting is not None else None)

    def update_lumens(self, tracks: LumenTracks) -> Heading | None:
        if tracks.seq in self._depth:
            return self._join(tracks)
        if self._depth and tracks.seq < next(iter(self._depth)):
            self.counters.lumens_without_depth += 1  # its frame is older than any depth kept
            return None
        self._remember(self._lumens, tracks.seq, tracks, "lumens_without_depth")
        return None

    def _remember(self, store: collections.OrderedDict, seq: int, value, counter: str) -> None:
        store[seq] = value
        while len(store) > JOIN_WINDOW:
            store.popitem(last=False)
            setattr(self.counters, counter, getattr(self.counters, counter) + 1)

    def _join(self, tracks: LumenTracks) -> Heading:
        depth_mm, K = self._depth.pop(tracks.seq)
        self.counters.joined += 1
        boxes = np.array([t.box_xyxy for t in tracks.tracks]).reshape(-1, 4)
        ids = np.array([t.track_id for t in tracks.tracks], dtype=np.int64)
        h = vanishing_heading(depth_mm, boxes, K, ids)
        return Heading(
            tracks.seq,
            tracks.stamp_ns,
            h.valid,
            h.d_cam,
            None,
            h.theta,
            h.phi,
            np.array([r.ray_cam for r in h.rays]).reshape(-1, 3),
            np.array([r.weight for r in h.rays]),
            np.array([r.track_id for r in h.rays], dtype=np.int64),
        )
