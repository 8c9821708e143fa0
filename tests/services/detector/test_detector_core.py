import threading

import numpy as np

from services.detector.core import DetectorCore
from services.detector.model import Detections, DetectorParams, postprocess
from services.detector.service import run
from shared.fake_bus import FakeBus
from shared.messages import Frame, Stream
from tests.helpers import example, wait_until


class FixedDetector:
    """Stands in for the network: one box that drifts right, and none on frame 3."""

    def __init__(self) -> None:
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        if self.calls == 3:
            return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
        x = 10.0 + self.calls
        return Detections(np.array([[x, 10.0, x + 20, 30.0]]), np.array([0.8]), np.array([0]))


def test_the_detector_core_tracks_every_frame_and_keeps_the_frame_stamp():
    core = DetectorCore(FixedDetector())
    frame = example(Frame)
    outputs = [core.update(frame) for _ in range(6)]
    assert all(o.seq == frame.seq and o.stamp_ns == frame.stamp_ns for o in outputs)
    assert [len(o.tracks) for o in outputs] == [1, 1, 0, 1, 1, 1]
    assert {t.track_id for o in outputs for t in o.tracks} == {0}


def test_postprocess_decodes_yolo_output_and_suppresses_overlaps():
    raw = np.zeros((1, 5, 4), np.float32)
    raw[0, :, 0] = [50, 50, 20, 20, 0.9]  # cx cy w h score, in 100-px input pixels
    raw[0, :, 1] = [51, 50, 20, 20, 0.8]  # overlaps the first: suppressed
    raw[0, :, 2] = [10, 10, 8, 8, 0.6]
    raw[0, :, 3] = [80, 80, 10, 10, 0.1]  # below the threshold
    det = postprocess(raw, (200, 100), DetectorParams(imgsz=100, conf=0.25, iou=0.5))
    assert len(det.scores) == 2
    assert np.allclose(det.boxes_xyxy[0], [80, 40, 120, 60])  # x scaled by 2, y by 1
    assert det.scores[0] == np.float32(0.9)


def test_the_detector_service_counts_bad_frames_and_publishes_tracks():
    bus = FakeBus("detector")
    stop = threading.Event()
    thread = threading.Thread(target=run, args=(bus, DetectorCore(FixedDetector()), stop))
    thread.start()
    try:
        assert wait_until(lambda: len(bus._subscribers) >= 1)
        bus.inject(bus.keys.stream(Stream.FRAME), b"\x00")
        bus.publish(Stream.FRAME, example(Frame))
        assert wait_until(lambda: len(bus.sent[Stream.LUMENS]) == 1)
    finally:
        stop.set()
        thread.join(5)
    assert bus.stats.counters("frame").decode_errors == 1
