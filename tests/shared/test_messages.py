import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import codec
from shared.errors import MessageError
from shared.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    DepthEncoding,
    DepthMap,
    Frame,
    FrameEncoding,
    FusedState,
    Heading,
    LumenTracks,
    Stream,
    TruthPose,
    VoPose,
    decode,
    parse_streams,
    to_plain,
)
from tests.fuzz.strategies import msgpack_values  # nested msgpack-able values
from tests.helpers import every_message, example


def _same(a, b) -> bool:
    return type(a) is type(b) and _eq(to_plain(a), to_plain(b))


def _eq(x, y) -> bool:
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(_eq(x[k], y[k]) for k in x)
    if isinstance(x, list):
        return len(x) == len(y) and all(_eq(a, b) for a, b in zip(x, y, strict=True))
    return x == y


@pytest.mark.parametrize("message", every_message(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message):
    back = type(message).from_msgpack(message.to_msgpack())
    assert _same(message, back)
    assert _same(message, decode(message.STREAM, message.to_msgpack()))


def test_every_stream_has_a_message_type():
    assert set(MESSAGE_TYPES) == set(Stream)


def test_the_examples_hold_every_message_type_and_are_found_by_type():
    assert {type(m) for m in every_message()} == set(MESSAGE_TYPES.values())
    assert example(Frame).encoding is not FrameEncoding.JPEG
    assert example(Frame, encoding=FrameEncoding.JPEG).encoding is FrameEncoding.JPEG
    assert example(FusedState).map is not None and example(FusedState, map=None).map is None
    with pytest.raises(LookupError, match="no Heading"):
        example(Heading, seq=-1)


def test_frame_image_survives_bgr8_exactly_and_jpeg_approximately():
    raw, jpeg = example(Frame), example(Frame, encoding=FrameEncoding.JPEG)
    assert np.array_equal(Frame.from_msgpack(raw.to_msgpack()).image(), raw.image())
    assert jpeg.encoding is FrameEncoding.JPEG
    assert Frame.from_msgpack(jpeg.to_msgpack()).image().shape == (48, 64, 3)


def test_depth_round_trips_in_mm():
    depth = example(DepthMap, encoding=DepthEncoding.UINT16)
    back = decode(Stream.DEPTH, depth.to_msgpack())
    assert np.allclose(back.depth_mm(), depth.depth_mm())
    assert back.depth_mm().max() > 1.0  # scale applied: uint16 units of 0.01 mm


def _raw(message) -> dict:
    return msgpack.unpackb(message.to_msgpack())


def _pack(raw: dict) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def _error(cls, raw: dict) -> MessageError:
    with pytest.raises(MessageError) as info:
        cls.from_msgpack(_pack(raw))
    return info.value


def test_wrong_schema_version_names_the_field():
    raw = _raw(example(Frame))
    raw["schema"] = SCHEMA_VERSION + 1
    err = _error(Frame, raw)
    assert (err.stream, err.field) == ("frame", "schema")


def test_wrong_type_is_refused():
    raw = _raw(example(TruthPose))
    err = _error(Frame, raw)
    assert err.field == "type"


def test_nan_in_an_array_names_stream_and_field():
    message = example(TruthPose)
    raw = _raw(message)
    T = message.T_world_cam.copy()
    T[0, 3] = math.nan
    raw["T_world_cam"] = codec.Array(("float64",), (4, 4)).encode(T)
    err = _error(TruthPose, raw)
    assert (err.stream, err.field) == ("truth", "T_world_cam")
    assert "NaN" in err.reason


def test_wrong_shape_and_nested_paths_are_named():
    tracks = example(LumenTracks)
    raw = _raw(tracks)
    raw["tracks"][1]["box_xyxy"] = codec.Array(("float64",), (3,)).encode(np.zeros(3))
    err = _error(LumenTracks, raw)
    assert err.field == "tracks.1.box_xyxy"


def test_inverted_box_is_refused():
    raw = _raw(example(LumenTracks))
    raw["tracks"][0]["box_xyxy"] = codec.Array(("float64",), (4,)).encode(np.array([10.0, 0, 5, 5]))
    assert _error(LumenTracks, raw).field == "tracks.0.box_xyxy"


def test_array_beyond_the_size_limit_is_refused_before_allocation():
    raw = _raw(example(DepthMap))
    raw["data"] = {"dtype": "<f2", "shape": [16384, 16384], "data": b""}
    err = _error(DepthMap, raw)
    assert err.field == "data" and "exceeds" in err.reason


def test_bgr8_size_mismatch_and_bad_K_are_refused():
    raw = _raw(example(Frame))
    raw["data"] = raw["data"][:-1]
    assert _error(Frame, raw).field == "data"
    raw = _raw(example(Frame))
    raw["K"] = codec.Array(("float64",), (3, 3)).encode(np.zeros((3, 3)))
    assert _error(Frame, raw).field == "K"


def test_huge_strings_and_unknown_fields_are_refused():
    raw = _raw(example(VoPose))
    raw["backend"] = "x" * 10_000
    assert _error(VoPose, raw).field == "backend"
    raw = _raw(example(VoPose))
    raw["extra"] = 1
    assert "unknown" in _error(VoPose, raw).reason


def test_heading_lengths_must_agree():
    raw = _raw(example(Heading))
    raw["weights"] = codec.Array(("float64",), (None,)).encode(np.ones(1))
    assert _error(Heading, raw).field == "weights"


def test_parse_streams():
    assert parse_streams("frame, truth") == (Stream.FRAME, Stream.TRUTH)
    with pytest.raises(Exception, match="unknown streams"):
        parse_streams("frame,nope")


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=256), stream=st.sampled_from(list(Stream)))
def test_random_bytes_raise_only_message_error(payload, stream):
    with contextlib.suppress(MessageError):
        decode(stream, payload)


@settings(max_examples=300, deadline=None)
@given(message=st.sampled_from(every_message()), data=st.data())
def test_mutated_maps_raise_only_message_error(message, data):
    raw = _raw(message)
    key = data.draw(st.sampled_from(sorted(raw)))
    raw[key] = data.draw(msgpack_values)
    if data.draw(st.booleans()):
        raw[data.draw(st.text(max_size=8))] = data.draw(msgpack_values)
    with contextlib.suppress(MessageError):
        decode(message.STREAM, _pack(raw))


@settings(max_examples=200, deadline=None)
@given(
    raw=st.dictionaries(st.text(max_size=10), msgpack_values, max_size=8),
    stream=st.sampled_from(list(Stream)),
)
def test_random_maps_raise_only_message_error(raw, stream):
    raw.setdefault("schema", SCHEMA_VERSION)
    raw.setdefault("type", MESSAGE_TYPES[stream].__name__)
    with contextlib.suppress(MessageError):
        decode(stream, _pack(raw))


@pytest.mark.parametrize("version", [True, 1.0])
def test_a_schema_that_only_equals_the_version_is_refused(version):
    raw = _raw(example(Frame))
    raw["schema"] = version
    assert _error(Frame, raw).field == "schema"


def test_errors_quote_hostile_values_briefly():
    raw = _raw(example(VoPose))
    raw["state"] = "x" * 60_000
    assert len(str(_error(VoPose, raw))) < 200
    raw = _raw(example(VoPose))
    raw["k" * 60_000] = 1
    assert len(str(_error(VoPose, raw))) < 200
    raw = _raw(example(Frame))
    raw["schema"] = b"\x00" * 1_000_000
    assert len(str(_error(Frame, raw))) < 200


def test_a_rotation_block_of_huge_entries_is_refused_without_overflow():
    raw = _raw(example(TruthPose))
    T = np.eye(4)
    T[:3, :3] *= 1e300
    raw["T_world_cam"] = codec.Array(("float64",), (4, 4)).encode(T)
    assert _error(TruthPose, raw).field == "T_world_cam"  # and no RuntimeWarning (warnings are errors)


@pytest.mark.parametrize(
    "entry, value", [((0, 0), 5e-324), ((1, 1), 1e300), ((0, 2), -1e300), ((0, 1), 1e7), ((1, 1), 1e-4)]
)
def test_intrinsics_no_camera_has_are_refused(entry, value):
    raw = _raw(example(Frame))
    K = example(Frame).K.copy()
    K[entry] = value
    raw["K"] = codec.Array(("float64",), (3, 3)).encode(K)
    assert _error(Frame, raw).field == "K"


def test_a_heading_from_before_the_lead_field_still_reads_and_a_lead_must_be_one_of_its_tracks():
    heading = example(Heading)
    assert heading.lead_track_id is not None
    raw = msgpack.unpackb(heading.to_msgpack())
    del raw["lead_track_id"]  # a recording made before Heading named its lead
    assert Heading.from_msgpack(msgpack.packb(raw)).lead_track_id is None
    raw["lead_track_id"] = int(heading.track_ids.max()) + 1
    assert _error(Heading, raw).field == "lead_track_id"


def test_a_heading_from_before_the_boxes_half_angles_still_reads_and_they_must_match_the_rays():
    heading = example(Heading)
    assert heading.half_angles_rad is not None and len(heading.half_angles_rad) == len(heading.rays_cam)
    raw = msgpack.unpackb(heading.to_msgpack())
    del raw["half_angles_rad"]  # a recording made before Heading carried them
    assert Heading.from_msgpack(msgpack.packb(raw)).half_angles_rad is None
    raw["half_angles_rad"] = codec.Array(("float64",), (None,)).encode(np.ones(len(heading.rays_cam) + 1))
    assert _error(Heading, raw).field == "half_angles_rad"


def test_a_fused_state_from_before_the_map_field_still_reads_and_has_no_map():
    with_map, plain = example(FusedState), example(FusedState, map=None)
    raw = msgpack.unpackb(plain.to_msgpack())
    del raw["map"]  # a recording made before FusedState had it
    old = FusedState.from_msgpack(msgpack.packb(raw))
    assert old.map is None and old.to_msgpack() == plain.to_msgpack()
    again = FusedState.from_msgpack(with_map.to_msgpack())
    assert again.map.label == "RLL.1" and again.map.target_path.tolist() == [12, 5, 2, 6, 30]
    raw = msgpack.unpackb(with_map.to_msgpack())
    del raw["map"]["label"]  # inside the map nothing may be left out
    with pytest.raises(MessageError, match=r"state\.map\.label: missing"):
        FusedState.from_msgpack(msgpack.packb(raw))
