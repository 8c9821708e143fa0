"""SORT: Simple Online and Realtime Tracking (Bewley et al., 2016), as the paper uses it.

The tracker is :class:`SortTracker`; its docstring says where it differs from the reference code.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclasses.dataclass(frozen=True)
class SortParams:
    max_age: int = 3  # frames a track survives without a matched detection
    min_hits: int = 3  # consecutive hits before a track is reported
    iou_threshold: float = 0.2  # below this a detection does not match a track


@dataclasses.dataclass(frozen=True)
class Track:
    track_id: int
    box_xyxy: np.ndarray
    score: float
    class_id: int


def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """Pairwise IoU of two box sets, (N, 4) x (M, 4) -> (N, M)."""
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 4)[:, None, :]
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(-1, 4)[None, :, :]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


def _to_z(box: np.ndarray) -> np.ndarray:
    w, h = box[2] - box[0], box[3] - box[1]
    return np.array([box[0] + w / 2, box[1] + h / 2, w * h, w / max(h, 1e-6)])


def _to_box(x: np.ndarray) -> np.ndarray:
    s, r = max(x[2], 1e-6), max(x[3], 1e-6)
    w = np.sqrt(s * r)
    h = s / w
    return np.array([x[0] - w / 2, x[1] - h / 2, x[0] + w / 2, x[1] + h / 2])


class _KalmanBox:
    """The SORT motion model with the original paper's noise settings."""

    F = np.eye(7) + np.eye(7, k=4)[:7]  # u += u', v += v', s += s'
    H = np.eye(4, 7)

    def __init__(self, box: np.ndarray) -> None:
        self.x = np.zeros(7)
        self.x[:4] = _to_z(box)
        self.P = np.diag([10.0, 10.0, 10.0, 10.0, 1e4, 1e4, 1e4])
        self.Q = np.diag([1.0, 1.0, 1.0, 1.0, 0.01, 0.01, 1e-4])
        self.R = np.diag([1.0, 1.0, 10.0, 10.0])

    def predict(self) -> np.ndarray:
        if self.x[2] + self.x[6] <= 0:  # area must stay positive
            self.x[6] = 0.0
        self.x = self.F @ self.x
        self.P = self.F @ self.P @ self.F.T + self.Q
        return _to_box(self.x)

    def update(self, box: np.ndarray) -> None:
        y = _to_z(box) - self.H @ self.x
        S = self.H @ self.P @ self.H.T + self.R
        K = self.P @ self.H.T @ np.linalg.inv(S)
        self.x = self.x + K @ y
        self.P = (np.eye(7) - K @ self.H) @ self.P


class _TrackState:
    def __init__(self, track_id: int, box: np.ndarray, score: float, class_id: int) -> None:
        self.id = track_id
        self.kf = _KalmanBox(box)
        self.score = score
        self.class_id = class_id
        self.hits = 1
        self.hit_streak = 1
        self.since_update = 0
        self.confirmed = False


class SortTracker:
    """``update(boxes, scores, classes) -> confirmed tracks``; call it every frame, even with none.

    Each track is a constant-velocity Kalman filter on the box centre, area and
    aspect ratio, ``[u, v, s, r, u', v', s']``; detections are associated to the
    tracks' predictions by the Hungarian algorithm on IoU. A track is reported
    once it has ``min_hits`` consecutive hits (or from the first frames of a run),
    and is dropped after ``max_age`` frames without one, so an ID survives a short
    dropout. The ID counter belongs to the tracker instance, not to the module.

    One deliberate difference from the reference code: there, a track re-matched
    after a dropout must collect ``min_hits`` hits again before it is reported.
    Here a track that was confirmed once is reported as soon as it is matched
    again, so a lumen missed for a frame or two keeps its ID in the output too.
    """

    def __init__(self, params: SortParams = SortParams()) -> None:
        self.params = params
        self._tracks: list[_TrackState] = []
        self._next_id = 0
        self.frame = 0

    def update(
        self, boxes_xyxy: np.ndarray, scores: np.ndarray | None = None, classes: np.ndarray | None = None
    ) -> list[Track]:
        boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        scores = np.ones(len(boxes)) if scores is None else np.asarray(scores, dtype=np.float64)
        classes = np.zeros(len(boxes), int) if classes is None else np.asarray(classes, dtype=int)
        self.frame += 1
        predicted = np.array([t.kf.predict() for t in self._tracks]).reshape(-1, 4)
        finite = np.isfinite(predicted).all(axis=1)
        self._tracks = [t for t, ok in zip(self._tracks, finite, strict=True) if ok]
        predicted = predicted[finite]
        matches, unmatched = self._associate(boxes, predicted)
        for d, t in matches:
            track = self._tracks[t]
            track.kf.update(boxes[d])
            track.score, track.class_id = float(scores[d]), int(classes[d])
            track.hits += 1
            track.hit_streak += 1
            track.since_update = 0
        matched_tracks = {t for _, t in matches}
        for i, track in enumerate(self._tracks):
            if i not in matched_tracks:
                track.since_update += 1
                track.hit_streak = 0
        for d in unmatched:
            self._tracks.append(_TrackState(self._next_id, boxes[d], float(scores[d]), int(classes[d])))
            self._next_id += 1
        self._tracks = [t for t in self._tracks if t.since_update <= self.params.max_age]
        early = self.frame <= self.params.min_hits
        for track in self._tracks:
            track.confirmed = track.confirmed or track.hit_streak >= self.params.min_hits or early
        return [
            Track(t.id, _to_box(t.kf.x), t.score, t.class_id)
            for t in self._tracks
            if t.since_update == 0 and t.confirmed
        ]

    def _associate(self, boxes: np.ndarray, predicted: np.ndarray) -> tuple[list[tuple[int, int]], list[int]]:
        if len(predicted) == 0 or len(boxes) == 0:
            return [], list(range(len(boxes)))
        iou = iou_matrix(boxes, predicted)
        rows, cols = linear_sum_assignment(-iou)
        matches = [(r, c) for r, c in zip(rows, cols, strict=True) if iou[r, c] >= self.params.iou_threshold]
        matched = {r for r, _ in matches}
        return matches, [d for d in range(len(boxes)) if d not in matched]
