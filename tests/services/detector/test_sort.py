import numpy as np

from services.detector.sort import SortParams, SortTracker, iou_matrix


def _box(cx, cy, w=20.0, h=20.0):
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def test_iou_matrix():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    assert np.allclose(iou_matrix(a, b), [[1.0, 50 / 150, 0.0]])


def test_ids_persist_through_a_two_frame_dropout():
    tracker = SortTracker(SortParams(max_age=3, min_hits=3))
    ids = []
    for frame in range(12):
        boxes = [] if frame in (6, 7) else [_box(50 + 2 * frame, 60)]
        tracks = tracker.update(np.array(boxes).reshape(-1, 4))
        ids.append([t.track_id for t in tracks])
    assert ids[6] == ids[7] == []
    assert {i for row in ids for i in row} == {0}  # one lumen, one id, before and after
    assert ids[8] == [0]  # reported again at once


def test_crossing_tracks_do_not_swap_in_the_simple_case():
    tracker = SortTracker()
    seen = {}
    for frame in range(20):
        a, b = _box(20 + 5 * frame, 50), _box(120 - 5 * frame, 56)  # they pass each other at frame 10
        for track in tracker.update(np.stack([a, b])):
            x = (track.box_xyxy[0] + track.box_xyxy[2]) / 2
            seen.setdefault(track.track_id, []).append((frame, x))
    assert len(seen) == 2
    for xs in seen.values():
        direction = np.sign(np.diff([x for _f, x in xs]))
        assert abs(direction.sum()) == len(direction)  # each id keeps moving one way


def test_a_new_lumen_gets_a_new_id_and_a_lost_one_expires():
    tracker = SortTracker(SortParams(max_age=2, min_hits=1))
    assert [t.track_id for t in tracker.update(np.array([_box(30, 30)]))] == [0]
    tracks = tracker.update(np.array([_box(31, 30), _box(90, 90)]))
    assert sorted(t.track_id for t in tracks) == [0, 1]
    for _ in range(3):
        tracker.update(np.zeros((0, 4)))  # called every frame, even with no detections
    assert [t.track_id for t in tracker.update(np.array([_box(31, 30)]))] == [2]


def test_each_tracker_counts_its_own_ids():
    a, b = SortTracker(SortParams(min_hits=1)), SortTracker(SortParams(min_hits=1))
    a.update(np.array([_box(10, 10)]))
    assert [t.track_id for t in b.update(np.array([_box(10, 10)]))] == [0]
