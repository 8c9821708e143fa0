"""The depth service's pure steps: a frame gives a depth map; lumens of a seq join it into a heading."""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable

import numpy as np

from services.depth.heading import vanishing_heading
from shared.fov import fill_invalid
from shared.messages import DepthEncoding, DepthMap, Frame, Heading, LumenTracks

# Frames whose depth waits for its lumens (and lumens for their depth); the
# detector is at most a few frames behind, and older entries are dropped.
JOIN_WINDOW = 16
JOINED_MEMORY = 4 * JOIN_WINDOW  # frames joined lately, so that a repeat is known as one
RUN_SEQS = 64  # depth maps this near in seq (and later in stamp) are of the same run as some lumens

Key = tuple[int, int]  # (seq, stamp_ns): the frame a message comes from


@dataclasses.dataclass
class JoinCounters:
    joined: int = 0
    lumens_without_depth: int = 0  # their frame's depth was dropped or never computed
    depth_without_lumens: int = 0
    duplicates: int = 0  # a frame or lumens of a frame already joined or waiting: not joined again
    stamp_mismatch: int = 0  # lumens whose seq has a depth of another stamp: another frame, never joined
    size_mismatch: int = 0  # lumens of another image size than their frame: an invalid heading
    invalid: int = 0  # depth maps with non-finite values (zeroed), headings whose rays were not finite


class DepthCore:
    """``update_frame(frame) -> DepthMap``; ``update_lumens(tracks) -> Heading | None``.

    A heading is the paper's join of the lumens and the depth of the *same*
    frame; whichever arrives first waits for the other. The same frame means
    the same seq *and* stamp, so that nothing joins across runs (a restarted
    source numbers its frames from 0 again) and entries of another run simply
    age out. A frame or lumens of a frame already joined, or already waiting,
    is a duplicate: the first one is kept and nothing is joined twice (a
    repeated frame still gets its depth map, which the service publishes).
    Lumens whose image size is not their frame's cannot be placed on its depth
    map: they give an invalid heading. Stamps are otherwise not interpreted.
    """

    def __init__(
        self,
        estimate_depth_mm: Callable[[np.ndarray], np.ndarray],
        encoding: DepthEncoding = DepthEncoding.FLOAT16,
    ) -> None:
        self.estimate_depth_mm = estimate_depth_mm
        self.encoding = encoding
        self._depth: collections.OrderedDict[Key, tuple[np.ndarray, np.ndarray]] = collections.OrderedDict()
        self._lumens: collections.OrderedDict[Key, LumenTracks] = collections.OrderedDict()
        self._joined: collections.OrderedDict[Key, None] = collections.OrderedDict()
        self.counters = JoinCounters()

    def update_frame(self, frame: Frame) -> tuple[DepthMap, Heading | None]:
        mask = frame.valid_mask()
        depth_mm = self.estimate_depth_mm(fill_invalid(frame.image(), mask))
        if mask is not None and mask.shape == depth_mm.shape:
            # Off the field of view (black, "deep" to a network) or on an overlay: no depth, which
            # every consumer reads as 0, so the heading's deepest pixels come from the image alone.
            depth_mm = np.where(mask > 0, depth_mm, 0).astype(depth_mm.dtype)
        finite = np.isfinite(depth_mm)
        if not finite.all():  # 0 is "no depth" to every consumer
            self.counters.invalid += 1
            depth_mm = np.where(finite, depth_mm, 0).astype(depth_mm.dtype)
        message = DepthMap.from_mm(
            depth_mm,
            seq=frame.seq,
            stamp_ns=frame.stamp_ns,
            encoding=self.encoding,
            scale_mm=1.0 if self.encoding is DepthEncoding.FLOAT16 else 0.01,
        )
        key = (frame.seq, frame.stamp_ns)
        if key in self._joined or key in self._depth:
            self.counters.duplicates += 1
            return message, None
        self._remember(self._depth, key, (depth_mm, frame.K), "depth_without_lumens")
        waiting = self._lumens.pop(key, None)
        return message, (self._join(waiting) if waiting is not None else None)

    def update_lumens(self, tracks: LumenTracks) -> Heading | None:
        key = (tracks.seq, tracks.stamp_ns)
        if key in self._joined or key in self._lumens:
            self.counters.duplicates += 1
            return None
        if key in self._depth:
            return self._join(tracks)
        if any(seq == tracks.seq for seq, _ in self._depth):
            self.counters.stamp_mismatch += 1
            return None
        # Depth maps of this run (near in seq, later in stamp) are kept, all of later frames: this
        # one's depth was dropped or never computed, and waiting for it would only hold a place.
        run = [(seq, stamp) for seq, stamp in self._depth if abs(seq - tracks.seq) <= RUN_SEQS]
        if run and all(seq > tracks.seq and stamp > tracks.stamp_ns for seq, stamp in run):
            self.counters.lumens_without_depth += 1
            return None
        self._remember(self._lumens, key, tracks, "lumens_without_depth")
        return None

    def _remember(self, store: collections.OrderedDict, key: Key, value, counter: str) -> None:
        store[key] = value
        while len(store) > JOIN_WINDOW:
            store.popitem(last=False)
            setattr(self.counters, counter, getattr(self.counters, counter) + 1)

    def _join(self, tracks: LumenTracks) -> Heading:
        key = (tracks.seq, tracks.stamp_ns)
        depth_mm, K = self._depth.pop(key)
        self._joined[key] = None
        while len(self._joined) > JOINED_MEMORY:
            self._joined.popitem(last=False)
        self.counters.joined += 1
        boxes = np.array([t.box_xyxy for t in tracks.tracks]).reshape(-1, 4)
        ids = np.array([t.track_id for t in tracks.tracks], dtype=np.int64)
        if (tracks.width, tracks.height) != (depth_mm.shape[1], depth_mm.shape[0]):
            self.counters.size_mismatch += 1
            boxes, ids = boxes[:0], ids[:0]  # boxes of another image: no ray from them
        h = vanishing_heading(depth_mm, boxes, K, ids)
        if h.valid and not (np.isfinite(h.d_cam).all() and abs(np.linalg.norm(h.d_cam) - 1) < 1e-6):
            self.counters.invalid += 1
            h = vanishing_heading(depth_mm, boxes[:0], K, ids[:0])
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
            h.lead_track_id,
            np.array([r.half_angle_rad for r in h.rays]),
        )
