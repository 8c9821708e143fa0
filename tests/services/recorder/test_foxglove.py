"""The Foxglove views: written with the SDK's schemas, read back and decoded with the mcap library."""

import dataclasses

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from services.recorder.writer import RecordingOptions, RecordingWriter
from shared.airway_map import AirwayMap
from shared.foxglove_views import FoxgloveView
from shared.messages import Frame, FrameEncoding, FusedState, Stream
from shared.recording import iter_recorded
from sim.tree import generate_tree
from tests.helpers import every_message, example


def _record(tmp_path):
    path = tmp_path / "fox.mcap"
    writer = RecordingWriter(path, {}, RecordingOptions())
    view = FoxgloveView()
    messages = every_message()
    for m in messages:
        writer.write(f"bronchovo/t/{m.STREAM.value}", m.STREAM, m.to_msgpack(), m.stamp_ns, m.stamp_ns)
        for fm in view.convert(m):
            writer.write_foxglove(fm, m.stamp_ns, m.stamp_ns)
    writer.close()
    return path, messages


def test_foxglove_channels_decode_with_their_schemas(tmp_path):
    path, messages = _record(tmp_path)
    sent = {m.STREAM: m for m in reversed(messages)}  # the first message of each stream
    decoded = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = [c.topic for c in reader.get_summary().channels.values() if c.topic.startswith("/")]
        for schema, channel, _message, proto in reader.iter_decoded_messages(
            topics=topics, log_time_order=True
        ):
            if channel.topic.startswith("/foxglove/"):
                assert channel.message_encoding == "protobuf" and schema.name.startswith("foxglove.")
                decoded.setdefault(channel.topic, []).append(proto)
    assert {"/foxglove/camera", "/foxglove/lumens", "/foxglove/heading", "/foxglove/tf"} <= set(decoded)
    assert {"/foxglove/pose/fused", "/foxglove/pose/vo", "/foxglove/pose/truth"} <= set(decoded)

    frame = sent[Stream.FRAME]
    image = decoded["/foxglove/camera"][0]
    assert image.format == "jpeg" and image.frame_id == "camera"
    assert image.timestamp.seconds * 10**9 + image.timestamp.nanos == frame.stamp_ns
    jpeg_frame = Frame(
        frame.seq, frame.stamp_ns, frame.width, frame.height, FrameEncoding.JPEG, image.data, frame.K
    )
    # The same picture (the test frame is noise, so JPEG keeps its size and its mean, not its pixels).
    assert jpeg_frame.image().shape == frame.image().shape
    assert abs(jpeg_frame.image().mean() - frame.image().mean()) < 3

    lumens = decoded["/foxglove/lumens"][0]
    tracks = sent[Stream.LUMENS].tracks
    assert len(lumens.points) == len(tracks) and len(lumens.points[0].points) == 4
    assert lumens.points[0].points[0].x == tracks[0].box_xyxy[0]

    truth = sent[Stream.TRUTH]
    pose = decoded["/foxglove/pose/truth"][0]
    assert pose.frame_id == "world"
    assert np.allclose(
        [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z], truth.T_world_cam[:3, 3] / 1000
    )
    children = {t.child_frame_id for t in decoded["/foxglove/tf"]}
    assert children == {"tip_fused", "tip_vo", "tip_truth", "tip_map"}  # one fused state has a map pose


def test_readers_of_the_raw_streams_ignore_the_foxglove_channels(tmp_path):
    path, messages = _record(tmp_path)
    streams = [stream for _k, stream, _p, _l, _pub in iter_recorded(path) if stream is not None]
    assert sorted(s.value for s in streams) == sorted(m.STREAM.value for m in messages)


def test_with_an_airway_map_the_centreline_and_the_tips_map_pose_are_drawn_in_the_map_frame(tmp_path):
    airway = AirwayMap.from_tree(generate_tree(3))
    view = FoxgloveView(airway)
    with_map = example(FusedState)  # the one with a map
    path = tmp_path / "map.mcap"
    writer = RecordingWriter(path, {}, RecordingOptions())
    writer.write_foxglove(view.airway_scene(5), 5, 5)
    for seq in (8, 9):  # the same branch twice: its label is drawn once
        for fm in view.convert(dataclasses.replace(with_map, seq=seq, stamp_ns=10 * seq)):
            writer.write_foxglove(fm, 10 * seq, 10 * seq)
    writer.close()
    decoded = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, proto in reader.iter_decoded_messages(log_time_order=True):
            decoded.setdefault(channel.topic, []).append(proto)
    scene, label = decoded["/foxglove/airway"]
    (centreline,) = scene.entities
    assert centreline.frame_id == "map" and len(centreline.lines) == len(airway)
    trachea = centreline.lines[airway.root].points
    assert np.allclose(
        [trachea[-1].x, trachea[-1].y, trachea[-1].z], airway[airway.root].points_mm[-1] / 1000
    )
    assert label.entities[0].texts[0].text == "RLL.1 (70%)"
    poses = decoded["/foxglove/pose/map"]
    assert len(poses) == 2 and poses[0].frame_id == "map"
    assert np.isclose(poses[0].pose.position.x, with_map.map.T_map_cam[0, 3] / 1000)
    assert {"tip_map", "tip_fused"} <= {t.child_frame_id for t in decoded["/foxglove/tf"]}
