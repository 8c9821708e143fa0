"""The detector's pure step: a frame in, its tracked lumens out."""

from __future__ import annotations

import numpy as np

from services.detector.model import LumenDetector
from services.detector.sort import SortParams, SortTracker
from shared.fov import fill_invalid, on_valid_pixels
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
        self.outside_mask = 0  # detections dropped for lying off the frame's valid pixels

    def update(self, frame: Frame) -> LumenTracks:
        mask = frame.valid_mask()
        detections = self.detector.detect(fill_invalid(frame.image(), mask))
        boxes, scores, classes = detections.boxes_xyxy, detections.scores, detections.classes
        if mask is not None and len(boxes):
            # A box centred on the black around the field of view, or on a burnt-in overlay, is not a
            # lumen (dark corners look like one); dropped before SORT, so no track is fed by it.
            inside = centres_inside(boxes, mask)
            boxes, scores, classes = boxes[inside], scores[inside], classes[inside]
            self.outside_mask += int((~inside).sum())
        tracks = self.tracker.update(boxes, scores, classes)
        out = []
        for t in tracks:
            box = np.asarray(t.box_xyxy, dtype=np.float64)
            if not np.isfinite(box).all() or box[2] < box[0] or box[3] < box[1]:
                continue  # a degenerate Kalman box is not a lumen
            out.append(LumenTrack(t.track_id, box, float(np.clip(t.score, 0, 1)), t.class_id))
        return LumenTracks(frame.seq, frame.stamp_ns, frame.width, frame.height, tuple(out))


def centres_inside(boxes_xyxy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Which boxes have their centre on a valid pixel of ``mask`` (uint8, 255 valid); a centre off
    the image is read at the image's edge (a box may reach past it)."""
    h, w = mask.shape
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    centres = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2])
    centres = np.clip(centres, 0, [w - 1, h - 1])
    return np.isfinite(boxes).all(1) & on_valid_pixels(mask, centres)
