"""The detector's pure step: a frame in, its tracked lumens out."""

from __future__ import annotations

import numpy as np

from services.detector.model import LumenDetector
from services.detector.sort import SortParams, SortTracker
from shared.messages import Frame, LumenTrack, LumenTracks


class DetectorCore:
    """``update(frame) -> LumenTracks``: detect, then SORT, every frame (even with no detections).

    Frames are tracked in the order they arrive; seqs and stamps are only copied (SORT steps per
    frame, not per unit of time). A repeated frame is tracked again and gives a second lumens
    message of its seq, which the depth join drops as a duplicate.
    """

    def __init__(self, detector: LumenDetector, sort: SortParams | None = None) -> None:
        self.detector = detector
        self.tracker = SortTracker(sort or SortParams())

    def update(self, frame: Frame) -> LumenTracks:
        detections = self.detector.detect(frame.image())
        tracks = self.tracker.update(detections.boxes_xyxy, detections.scores, detections.classes)
        out = []
        for t in tracks:
            box = np.asarray(t.box_xyxy, dtype=np.float64)
            if not np.isfinite(box).all() or box[2] < box[0] or box[3] < box[1]:
                continue  # a degenerate Kalman box is not a lumen
            out.append(LumenTrack(t.track_id, box, float(np.clip(t.score, 0, 1)), t.class_id))
        return LumenTracks(frame.seq, frame.stamp_ns, frame.width, frame.height, tuple(out))
