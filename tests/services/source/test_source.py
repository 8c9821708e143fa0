import threading

import cv2
import numpy as np
import pytest

from services.source import readers
from services.source.core import FrameSource, FrameSourceConfig
from services.source.pacing import Pacer, Rate
from services.source.service import SourceConfig, open_reader, run
from shared.errors import ConfigError
from shared.fake_bus import FakeBus
from shared.messages import Frame, FrameEncoding, Stream, TruthPose
from shared.trajectory import Trajectory
from tests.helpers import write_image_folder


def test_image_folder_reads_in_name_order_and_passes_jpeg_through(tmp_path):
    paths = write_image_folder(tmp_path, 5, jpeg_every=2)
    items = list(readers.image_folder(tmp_path, fps=10))
    assert [i.name for i in items] == [p.name for p in paths]
    assert items[0].jpeg == paths[0].read_bytes()
    assert np.array_equal(items[1].image_bgr, cv2.imread(str(paths[1])))
    assert [i.media_time_s for i in items] == pytest.approx([0, 0.1, 0.2, 0.3, 0.4])


def test_bad_sources_name_the_path(tmp_path):
    with pytest.raises(ConfigError, match="nowhere"):
        open_reader(f"images:{tmp_path}/nowhere", Rate("orig"), ())
    with pytest.raises(ConfigError, match="no images"):
        open_reader(f"images:{tmp_path}", Rate("orig"), ())
    with pytest.raises(ConfigError, match="missing.avi"):
        open_reader(f"video:{tmp_path}/missing.avi", Rate("orig"), ())
    with pytest.raises(ConfigError, match="unknown kind"):
        open_reader("ftp:x", Rate("orig"), ())


def test_video_file_frames_and_times(tmp_path):
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20, (64, 48))
    for i in range(6):
        writer.write(np.full((48, 64, 3), i * 40, np.uint8))
    writer.release()
    items = list(readers.video_file(path))
    assert len(items) == 6
    assert np.diff([i.media_time_s for i in items]) == pytest.approx([0.05] * 5, abs=1e-3)


def test_frame_source_numbers_frames_and_joins_truth_by_time(tmp_path):
    write_image_folder(tmp_path, 4)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, 0, 3] = 10.0
    truth = Trajectory(np.array([0.0, 0.2]), T)  # covers the first three frames (0, 0.1, 0.2 s)
    clock = iter(range(1000, 2000)).__next__
    core = FrameSource(FrameSourceConfig(truth=truth), clock_ns=clock)
    outputs = [core.update(item) for item in readers.image_folder(tmp_path, fps=10)]
    frames = [Frame.from_msgpack(p) for out in outputs for s, p in out if s is Stream.FRAME]
    truths = [TruthPose.from_msgpack(p) for out in outputs for s, p in out if s is Stream.TRUTH]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert [t.seq for t in truths] == [0, 1, 2]
    assert [t.stamp_ns for t in truths] == [f.stamp_ns for f in frames[:3]]
    assert truths[1].T_world_cam[0, 3] == pytest.approx(5.0)


def test_pacer_fixed_rate_and_interrupt():
    now = [0.0]
    stop = threading.Event()
    pacer = Pacer(Rate.parse("10"), stop, clock=lambda: now[0])
    assert pacer.due(0.0) == 0.0
    pacer._count = 3
    assert pacer.due(123.0) == pytest.approx(0.3)
    stop.set()
    assert not Pacer(Rate.parse("orig"), stop).wait(0.0)
    with pytest.raises(ConfigError):
        Rate.parse("fast")


def test_run_publishes_every_image_once_on_a_fake_bus(tmp_path):
    write_image_folder(tmp_path, 3)
    bus = FakeBus("source")
    run(bus, SourceConfig(spec=f"images:{tmp_path}", rate=Rate.parse("max"), linger_s=0), threading.Event())
    frames = bus.sent_messages(Stream.FRAME)
    assert [f.seq for f in frames] == [0, 1, 2]
    assert all(f.encoding is FrameEncoding.BGR8 for f in frames)


def test_run_loops_and_stops_at_max_frames(tmp_path):
    write_image_folder(tmp_path, 2)
    bus = FakeBus("source")
    config = SourceConfig(
        spec=f"images:{tmp_path}", rate=Rate.parse("max"), loop=True, max_frames=5, linger_s=0
    )
    run(bus, config, threading.Event())
    assert [f.seq for f in bus.sent_messages(Stream.FRAME)] == [0, 1, 2, 3, 4]


def test_the_live_simulator_renders_exactly_unless_told_and_refuses_a_ray_stride_that_does_not_fit():
    from services.source.__main__ import build_parser
    from services.source.service import SimSourceOptions

    assert (
        build_parser().parse_args(["--source", "sim:1"]).sim_ray_stride == SimSourceOptions().ray_stride == 1
    )
    assert build_parser().parse_args(["--source", "sim:1", "--sim-ray-stride", "2"]).sim_ray_stride == 2
    with pytest.raises(ConfigError, match="ray stride 2 .* 255x256"):
        SimSourceOptions(size=(255, 256), ray_stride=2)
    with pytest.raises(ConfigError, match="ray stride 0"):
        SimSourceOptions(ray_stride=0)
    assert SimSourceOptions(size=(255, 256)).ray_stride == 1
