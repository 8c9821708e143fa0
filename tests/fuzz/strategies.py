"""Hostile payloads for every stream: garbage the decoder must refuse, and valid messages that are
semantically hostile (extreme but finite values, boxes off the image, depth maps of another size,
repeated and backward seqs and stamps).

A garbage payload comes with what the decoder must say about it: the fields (paths, as
MessageError names them) one of which it must name, or None where the payload may happen to be
valid (random bytes, a field replaced by a random value) and only the kind of error is checked.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import msgpack
import numpy as np
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from shared import codec
from shared.camera import Intrinsics
from shared.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    DepthEncoding,
    DepthMap,
    Frame,
    FrameEncoding,
    FusedState,
    Heading,
    Innovations,
    Looming,
    LumenTrack,
    LumenTracks,
    Message,
    ObserverStatus,
    Stream,
    TrackingState,
    TruthPose,
    TruthSource,
    VoPose,
)

W, H = 32, 24  # frames the fuzzer builds are small, so that each case is quick
K0 = Intrinsics.default_for(W, H).K
R_BODY_CAM = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
DT_NS = 100_000_000


class Payload:
    """A payload on a stream, and what the decoder must say about it (not a dataclass: hypothesis would
    print a dataclass field by field, megabytes of image bytes included, where this repr is short)."""

    __slots__ = ("stream", "data", "must_fail", "kind")

    def __init__(self, stream: Stream, data: bytes, must_fail: tuple[str, ...] | None, kind: str) -> None:
        self.stream = stream
        self.data = data
        self.must_fail = must_fail  # the decoder must name one of these fields (or a field under it)
        self.kind = kind

    def __repr__(self) -> str:  # hypothesis prints failing cases: keep them readable
        head = self.data[:48]
        return f"Payload({self.stream.value}, {self.kind}, {self.must_fail}, {len(self.data)} B {head!r})"


def names_field(error, fields: tuple[str, ...]) -> bool:
    return any(error.field == f or error.field.startswith(f + ".") for f in fields)


# -- values ------------------------------------------------------------------------------------------

EXTREME = [0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e300, -1e300, 1.7976931348623157e308, -1.7976931348623157e308]
NONFINITE = [math.nan, math.inf, -math.inf]
wild = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from(EXTREME))
modest = st.floats(-1e3, 1e3, allow_nan=False)

# seqs and stamps: mostly close together, so that a short case repeats and reverses them
seqs = st.one_of(
    st.integers(0, 6), st.integers(0, 300), st.sampled_from([2**31 - 1, 2**31, 2**32, 2**40, 2**63 - 1])
)
stamps = st.one_of(
    st.integers(0, 6).map(lambda k: k * DT_NS),
    st.integers(0, 10**12),
    st.sampled_from([0, 1, 10**18, 2**63 - 1]),
)

_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=20),
    st.binary(max_size=64),
)
msgpack_values = st.recursive(
    _leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


@st.composite
def unit_vectors(draw) -> np.ndarray:
    v = np.array([draw(st.floats(-1, 1)) for _ in range(3)])
    n = np.linalg.norm(v)
    if n < 1e-3:
        v, n = np.array([0.0, 0.0, 1.0]), 1.0
    return v / n


@st.composite
def rotations(draw) -> np.ndarray:
    special = draw(st.integers(0, 4))
    if special == 0:
        return np.eye(3)
    if special == 1:
        return R_BODY_CAM.copy()
    if special == 2:
        return np.diag([1.0, -1.0, -1.0])  # half a turn
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return Rotation.from_quat(q).as_matrix()


def _vec(draw, n: int, values=wild) -> np.ndarray:
    return np.array([draw(values) for _ in range(n)], dtype=np.float64)


# -- hostile but valid messages ------------------------------------------------------------------------


@st.composite
def images(draw, width: int | None = None, height: int | None = None) -> np.ndarray:
    w = width or draw(st.one_of(st.just(W), st.integers(1, 48)))
    h = height or draw(st.one_of(st.just(H), st.integers(1, 48)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pattern = draw(st.sampled_from(["noise", "blobs", "flat", "black", "white"]))
    if pattern == "noise":
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if pattern == "blobs":
        image = np.full((h, w, 3), 120, np.uint8)
        for _ in range(4):
            cv2.circle(image, (int(rng.integers(0, w)), int(rng.integers(0, h))), 3, (20, 20, 20), -1)
        return image
    return np.full((h, w, 3), {"flat": 128, "black": 0, "white": 255}[pattern], np.uint8)


@st.composite
def intrinsics(draw, width: int, height: int) -> np.ndarray:
    if draw(st.booleans()):
        return Intrinsics.default_for(width, height).K
    positive = st.one_of(
        st.floats(min_value=0, exclude_min=True, allow_infinity=False),
        st.sampled_from([5e-324, 1e-300, 1e-3, 1.0, 1e6, 1e300]),
    )
    K = np.eye(3)
    K[0, 0], K[1, 1] = draw(positive), draw(positive)
    K[0, 1], K[0, 2], K[1, 2] = draw(wild), draw(wild), draw(wild)
    return K


@st.composite
def frames(draw, seq=seqs, stamp=stamps, hostile_K: bool = True, image=None) -> Frame:
    image = draw(image if image is not None else images())
    h, w = image.shape[:2]
    encoding = draw(st.sampled_from(list(FrameEncoding)))
    frame = Frame.from_image(
        image, seq=draw(seq), stamp_ns=draw(stamp), K=Intrinsics.default_for(w, h).K, encoding=encoding
    )
    # K is set past the constructor's checks: it is the decoder's job to refuse a K it cannot use.
    if hostile_K:
        object.__setattr__(frame, "K", draw(intrinsics(w, h)))
    return frame


@st.composite
def lumen_tracks(draw, seq=seqs, stamp=stamps) -> LumenTracks:
    width = draw(st.one_of(st.just(W), st.integers(1, codec.MAX_DIM)))
    height = draw(st.one_of(st.just(H), st.integers(1, codec.MAX_DIM)))
    tracks = []
    for _ in range(draw(st.integers(0, 5))):
        coords = st.one_of(st.floats(-2 * W, 3 * W, allow_nan=False), wild)
        x1, x2 = sorted([draw(coords), draw(coords)])
        y1, y2 = sorted([draw(coords), draw(coords)])
        tracks.append(
            LumenTrack(
                draw(st.integers(0, 2**31 - 1)),
                np.array([x1, y1, x2, y2]),
                draw(st.floats(0, 1)),
                draw(st.integers(0, 1023)),
            )
        )
    return LumenTracks(draw(seq), draw(stamp), width, height, tuple(tracks))


@st.composite
def depth_maps(draw, seq=seqs, stamp=stamps, shape=None) -> DepthMap:
    if shape is not None:
        h, w = draw(shape)
    else:
        h = draw(st.one_of(st.just(H), st.integers(0, 40)))
        w = draw(st.one_of(st.just(W), st.integers(0, 40)))
    encoding = draw(st.sampled_from(list(DepthEncoding)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pattern = draw(st.sampled_from(["uniform", "zeros", "negative", "max", "bits"]))
    if encoding is DepthEncoding.UINT16:
        data = {
            "uniform": lambda: rng.integers(100, 8000, (h, w)),
            "zeros": lambda: np.zeros((h, w)),
            "negative": lambda: np.zeros((h, w)),
            "max": lambda: np.full((h, w), 65535),
            "bits": lambda: rng.integers(0, 65536, (h, w)),
        }[pattern]().astype(np.uint16)
    else:
        data = {
            "uniform": lambda: rng.uniform(1, 100, (h, w)),
            "zeros": lambda: np.zeros((h, w)),
            "negative": lambda: -rng.uniform(1, 100, (h, w)),
            "max": lambda: np.full((h, w), 65504.0),
            "bits": lambda: rng.integers(0, 65536, (h, w)).astype(np.uint16).view(np.float16),
        }[pattern]().astype(np.float16)
        data = np.where(np.isfinite(data), data, np.float16(0))
    scale = draw(st.one_of(st.sampled_from([1.0, 0.01, 1e-9, 1e9]), st.floats(1e-9, 1e9)))
    return DepthMap(draw(seq), draw(stamp), encoding, scale, data)


@st.composite
def headings(draw, seq=seqs, stamp=stamps) -> Heading:
    valid = draw(st.booleans())
    d_cam = draw(unit_vectors()) if valid else _vec(draw, 3, st.one_of(wild, st.just(0.0)))
    d_world = draw(st.one_of(st.none(), unit_vectors(), st.builds(lambda: np.zeros(3))))
    n = draw(st.integers(0, 4))
    rays = np.array([_vec(draw, 3) for _ in range(n)]).reshape(n, 3)
    weights = _vec(draw, n)
    ids = np.array([draw(st.integers(-(2**63), 2**63 - 1)) for _ in range(n)], dtype=np.int64)
    return Heading(draw(seq), draw(stamp), valid, d_cam, d_world, draw(wild), draw(wild), rays, weights, ids)


@st.composite
def vo_poses(draw, seq=seqs, stamp=stamps, translation=None) -> VoPose:
    T = np.eye(4)
    T[:3, :3] = draw(rotations())
    T[:3, 3] = _vec(draw, 3, translation or st.one_of(modest, wild))
    return VoPose(
        draw(seq),
        draw(stamp),
        T,
        draw(st.sampled_from(list(TrackingState))),
        draw(st.integers(0, 10**7)),
        draw(st.text(max_size=32)),
    )


@st.composite
def loomings(draw, seq=seqs, stamp=stamps) -> Looming:
    value = st.one_of(modest, wild)
    return Looming(
        draw(seq),
        draw(stamp),
        draw(value),
        draw(value),
        draw(st.one_of(st.none(), value)),
        draw(st.integers(0, 10**7)),
        draw(st.booleans()),
    )


@st.composite
def fused_states(draw, seq=seqs, stamp=stamps) -> FusedState:
    return FusedState(
        draw(seq),
        draw(stamp),
        _vec(draw, 3),
        draw(wild),
        draw(wild),
        draw(unit_vectors()),
        draw(rotations()),
        draw(wild),
        draw(wild),
        Innovations(_vec(draw, 3), draw(wild), _vec(draw, 3), _vec(draw, 3), draw(wild)),
        draw(st.sampled_from(list(ObserverStatus))),
    )


@st.composite
def truth_poses(draw, seq=seqs, stamp=stamps) -> TruthPose:
    T = np.eye(4)
    T[:3, :3] = draw(rotations())
    T[:3, 3] = _vec(draw, 3)
    return TruthPose(draw(seq), draw(stamp), T, draw(st.sampled_from(list(TruthSource))))


MESSAGES = {
    Stream.FRAME: frames,
    Stream.LUMENS: lumen_tracks,
    Stream.DEPTH: depth_maps,
    Stream.HEADING: headings,
    Stream.VO: vo_poses,
    Stream.LOOMING: loomings,
    Stream.STATE: fused_states,
    Stream.TRUTH: truth_poses,
}


def valid_payloads(stream: Stream, **kwargs) -> st.SearchStrategy[Payload]:
    return MESSAGES[stream](**kwargs).map(lambda m: Payload(stream, m.to_msgpack(), None, "valid"))


# -- garbage -------------------------------------------------------------------------------------------


def _pack(raw: Any) -> bytes:
    return msgpack.packb(raw, use_bin_type=True)


def _fields(cls: type, raw: dict, prefix: tuple = ()):
    """(path, spec, value) of every field of a message map, nested ones included."""
    for name, spec in codec._specs(cls):
        path, value = (*prefix, name), raw[name]
        if isinstance(spec, codec.Optional):
            spec = spec.inner
        yield path, spec, value
        if value is None:
            continue
        if isinstance(spec, codec.Nested):
            yield from _fields(spec.cls, value, path)
        elif isinstance(spec, codec.ListOf) and isinstance(spec.item, codec.Nested):
            for i, item in enumerate(value):
                yield from _fields(spec.item.cls, item, (*path, i))


def _dotted(path: tuple) -> str:
    return ".".join(map(str, path))


def _set(raw: dict, path: tuple, value: Any) -> None:
    node = raw
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _delete(raw: dict, path: tuple) -> None:
    node = raw
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]


_WRONG_TYPES = {
    codec.Float: ["1.0", [1.0], True, None, b"\x00"],
    codec.Int: [1.5, "1", True, None, [1]],
    codec.Bool: [1, "true", None, 0.0],
    codec.Str: [1, b"flow", None, ["x"]],
    codec.Enum: [1, None, ["ok"], b"ok", 2.5],
    codec.Bytes: ["text", [1, 2], None, 3],
    codec.Array: [[1.0, 2.0, 3.0], b"\x00" * 24, None, {"dtype": "<f8", "shape": [3]}, "array"],
    codec.ListOf: [{}, "x", None, 1],
    codec.Nested: [[], 1, None, "x"],
}
_DTYPES = ["<f8", ">f8", "<f4", "<f2", ">f2", "<u2", "|u1", "<i8", "<c16", "|b1", "<U4", "|O", "f8", "", "zz"]
_BAD_INTS = [-1, 2**64 - 1, -(2**63)]
_BAD_SCHEMAS = [0, 2, -1, 1.0, True, "1", None, [1], {"v": 1}, b"\x01", 2**64 - 1]


def _float_arrays(fields):
    return [
        (p, s, v)
        for p, s, v in fields
        if isinstance(s, codec.Array) and isinstance(v, dict) and v["dtype"][1] == "f" and len(v["data"]) > 0
    ]


@st.composite
def mutated(draw, stream: Stream, base: st.SearchStrategy[Message] | None = None) -> Payload:
    """A valid message of ``stream`` with one thing broken, and the field the decoder must blame."""
    cls = MESSAGE_TYPES[stream]
    if base is None:
        base = frames(hostile_K=False) if stream is Stream.FRAME else MESSAGES[stream]()
    message = draw(base)
    raw = msgpack.unpackb(message.to_msgpack())
    fields = list(_fields(cls, raw))
    kinds = [
        "schema",
        "type",
        "drop",
        "extra",
        "wrong_type",
        "nonfinite",
        "huge_string",
        "int_range",
        "huge_key",
        "replace",
    ]
    arrays = [(p, s, v) for p, s, v in fields if isinstance(s, codec.Array) and isinstance(v, dict)]
    if arrays:
        kinds += ["dtype", "shape", "data_len", "huge_shape"]
    if stream in (Stream.VO, Stream.TRUTH, Stream.STATE):
        kinds.append("not_rotation")
    if stream is Stream.FRAME:
        kinds += ["bad_K", "bgr_size"] if message.encoding is FrameEncoding.BGR8 else ["bad_K", "jpeg_lies"]
    if stream is Stream.HEADING:
        kinds.append("lengths")
        if message.valid:
            kinds.append("zero_direction")
    if stream is Stream.STATE:
        kinds.append("zero_direction")
    if stream is Stream.LUMENS and message.tracks:
        kinds.append("invert_box")
    if stream is Stream.DEPTH:
        kinds.append("encoding_mismatch")
    kind = draw(st.sampled_from(kinds))
    must: tuple[str, ...] | None

    if kind == "schema":
        raw["schema"] = draw(st.one_of(st.sampled_from(_BAD_SCHEMAS), msgpack_values.filter(_not_one)))
        must = ("schema",)
    elif kind == "type":
        other = [c.__name__ for c in MESSAGE_TYPES.values() if c is not cls]
        raw["type"] = draw(st.one_of(st.sampled_from(other), st.text(max_size=40), msgpack_values))
        if raw["type"] == cls.__name__:
            raw["type"] = None
        must = ("type",)
    elif kind == "drop":
        # An Optional field with a None default may be left out (recordings from before it): only a
        # required one's absence must be refused.
        required = [p for p, _, _ in fields if not _may_be_absent(cls, p)]
        path = draw(st.sampled_from(required))
        _delete(raw, path)
        must = (_dotted(path),)
    elif kind == "extra":
        # A Nested field that is None (an Optional left empty, such as a state's map) has no keys.
        parents = [()] + [p for p, s, v in fields if isinstance(s, codec.Nested) and isinstance(v, dict)]
        parents += [(*p, i) for p, s, v in fields if isinstance(s, codec.ListOf) for i in range(len(v))]
        parent = draw(st.sampled_from(parents))
        node = raw
        for key in parent:
            node = node[key]
        name = draw(st.text(min_size=1, max_size=12).filter(lambda n: n not in node))
        node[name] = draw(msgpack_values)
        must = (_dotted(parent) if parent else "<payload>",)
    elif kind == "wrong_type":
        path, spec, _ = draw(st.sampled_from(fields))
        choices = _WRONG_TYPES[type(spec)]
        if _is_optional(cls, path):
            choices = [c for c in choices if c is not None]
        _set(raw, path, draw(st.sampled_from(choices)))
        must = (_dotted(path),)
    elif kind == "nonfinite":
        floats = [(p, s, v) for p, s, v in fields if isinstance(s, codec.Float)]
        targets = floats + _float_arrays(fields)
        if not targets:
            return draw(mutated(stream, base))
        path, spec, value = draw(st.sampled_from(targets))
        bad = draw(st.sampled_from(NONFINITE))
        if isinstance(spec, codec.Array):
            array = np.frombuffer(value["data"], np.dtype(value["dtype"])).copy()
            array[draw(st.integers(0, array.size - 1))] = bad
            _set(raw, path, {**value, "data": array.tobytes()})
        else:
            _set(raw, path, bad)
        must = (_dotted(path),)
    elif kind == "huge_string":
        strings = [(p, s, v) for p, s, v in fields if isinstance(s, (codec.Str, codec.Enum))]
        target = draw(st.sampled_from([("type",)] + [p for p, _, _ in strings]))
        n = draw(st.sampled_from([33, 1025, 60_000, 70_000]))
        _set(raw, target, "x" * n)
        must = (_dotted(target), "<payload>")
    elif kind == "huge_key":
        raw["k" * draw(st.sampled_from([100, 60_000]))] = 1
        must = ("<payload>",)
    elif kind == "int_range":
        ints = [(p, s, v) for p, s, v in fields if isinstance(s, codec.Int)]
        path, _, _ = draw(st.sampled_from(ints))
        _set(raw, path, draw(st.sampled_from(_BAD_INTS)))
        must = (_dotted(path),)
    elif kind == "replace":
        path, _, _ = draw(st.sampled_from(fields))
        _set(raw, path, draw(msgpack_values))
        must = None
    elif kind == "dtype":
        path, spec, value = draw(st.sampled_from(arrays))
        dtype = draw(st.sampled_from([d for d in _DTYPES if d != value["dtype"]]))
        _set(raw, path, {**value, "dtype": dtype})
        must = (_dotted(path),)
    elif kind == "shape":
        path, spec, value = draw(st.sampled_from(arrays))
        shape = list(value["shape"])
        how = draw(st.sampled_from(["more_dims", "fewer_dims", "product", "not_int", "negative"]))
        if how == "more_dims":
            shape = [*shape, 1]
        elif how == "fewer_dims":
            shape = shape[:-1]
        elif how == "product":
            i = draw(st.integers(0, len(shape) - 1))
            shape[i] = shape[i] + 1 if shape[i] < codec.MAX_DIM else shape[i] - 1
        elif how == "not_int":
            shape[draw(st.integers(0, len(shape) - 1))] = draw(st.sampled_from([1.0, True, "3", None]))
        else:
            shape[draw(st.integers(0, len(shape) - 1))] = -1
        _set(raw, path, {**value, "shape": shape})
        must = (_dotted(path),)
    elif kind == "huge_shape":
        path, spec, value = draw(st.sampled_from(arrays))
        ndim = len(value["shape"])
        huge = draw(
            st.sampled_from(
                [[codec.MAX_DIM] * ndim, [2**40] * ndim, [2**62] * ndim, [codec.MAX_DIM + 1] * ndim]
            )
        )
        _set(raw, path, {**value, "shape": huge})  # the data is the original's: the header lies
        must = (_dotted(path),)
    elif kind == "data_len":
        path, spec, value = draw(st.sampled_from(arrays))
        data = value["data"]
        n = draw(st.integers(1, 16))
        data = data + b"\x00" * n if draw(st.booleans()) or len(data) < n else data[:-n]
        _set(raw, path, {**value, "data": data})
        must = (_dotted(path),)
    elif kind == "not_rotation":
        name = "R_world_cam" if stream is Stream.STATE else "T_world_cam"
        spec = dict(codec._specs(cls))[name]
        M = np.frombuffer(raw[name]["data"], "<f8").reshape(raw[name]["shape"]).copy()
        R = M[:3, :3]
        broken = draw(st.sampled_from(["reflection", "scaled", "shear", "zero", "last_row"]))
        if broken == "reflection":
            R[:] = -R
        elif broken == "scaled":
            R *= draw(st.sampled_from([2.0, 0.5, 1e300, 1.001]))
        elif broken == "shear":
            R[0, 1] += 0.5
        elif broken == "zero":
            R[:] = 0
        elif M.shape == (4, 4):
            M[3, 0] = 1.0
        else:
            R *= 3.0
        raw[name] = spec.encode(M)
        must = (name,)
    elif kind == "bad_K":
        K = message.K.copy()
        broken = draw(st.sampled_from(["last_row", "zero_f", "negative_f", "nan_f"]))
        if broken == "last_row":
            K[2] = [draw(wild), 0.0, 1.0] if draw(st.booleans()) else [0.0, 0.0, 2.0]
            if K[2, 0] == 0:
                K[2, 2] = 2.0
        elif broken == "zero_f":
            K[draw(st.sampled_from([(0, 0), (1, 1)]))] = 0.0
        elif broken == "negative_f":
            K[1, 1] = -abs(K[1, 1])
        else:
            K[0, 0] = math.nan
        raw["K"] = codec.Array(("float64",), (3, 3)).encode(K)
        must = ("K",)
    elif kind == "bgr_size":
        raw["width"] = raw["width"] + 1
        must = ("data",)
    elif kind == "jpeg_lies":
        claim = draw(st.sampled_from([(2048, 2048), (message.width + 1, message.height), (1, 1), (0, 0)]))
        if claim in ((message.width, message.height), (message.height, message.width)):
            claim = (message.width + 1, message.height + 2)
        raw["data"] = _jpeg_claiming(raw["data"], *claim)
        must = ("data",)
    elif kind == "lengths":
        n = len(message.rays_cam)
        raw["weights"] = codec.Array(("float64",), (None,)).encode(np.ones(n + 1))
        must = ("weights",)
    elif kind == "zero_direction":
        name = "d_hat" if stream is Stream.STATE else "d_cam"
        raw[name] = codec.Array(("float64",), (3,)).encode(np.zeros(3))
        must = (name,)
    elif kind == "invert_box":
        i = draw(st.integers(0, len(message.tracks) - 1))
        box = np.array([10.0, 0, 5, 5]) if draw(st.booleans()) else np.array([0.0, 10, 5, 5])
        raw["tracks"][i]["box_xyxy"] = codec.Array(("float64",), (4,)).encode(box)
        must = (f"tracks.{i}.box_xyxy",)
    else:  # encoding_mismatch
        raw["encoding"] = "uint16" if raw["encoding"] == "float16" else "float16"
        must = ("data",)
    return Payload(stream, _pack(raw), must, f"mutated:{kind}")


def _not_one(value) -> bool:
    return not (type(value) is int and value == SCHEMA_VERSION)


def _may_be_absent(cls: type, path: tuple) -> bool:
    """Whether the message type at ``path``'s parent lets its last key be left out."""
    node_cls = cls
    for key in path[:-1]:
        if isinstance(key, int):
            continue
        spec = dict(codec._specs(node_cls))[key]
        spec = spec.inner if isinstance(spec, codec.Optional) else spec
        spec = spec.item if isinstance(spec, codec.ListOf) else spec
        node_cls = spec.cls
    return path[-1] in codec._absent_allowed(node_cls)


def _is_optional(cls: type, path: tuple) -> bool:
    if len(path) != 1:
        return False
    return isinstance(dict(codec._specs(cls))[path[0]], codec.Optional)


def _jpeg_claiming(jpeg: bytes, width: int, height: int) -> bytes:
    """The same JPEG with its frame header (SOF0) claiming another size."""
    data = bytearray(jpeg)
    i = data.find(b"\xff\xc0")
    assert i > 0, "cv2 writes baseline JPEGs"
    data[i + 5 : i + 7] = height.to_bytes(2, "big")
    data[i + 7 : i + 9] = width.to_bytes(2, "big")
    return bytes(data)


LYING_HEADERS = [
    b"",
    b"\xc0",
    b"\xc6" + (100 * 2**20).to_bytes(4, "big") + b"abc",  # a 100 MiB bin, 3 bytes of it
    b"\xc5\xff\xff" + b"x" * 10,
    b"\xdd\xff\xff\xff\xff",  # an array of 4 G items
    b"\xdf\xff\xff\xff\xff",  # a map of 4 G pairs
    b"\xdb\xff\xff\xff\xff" + b"x",  # a 4 GB string
    b"\x91" * 100_000 + b"\xc0",  # nesting deeper than any stack
    b"\xc7\x01\x05x",  # an ext type
    b"\xd4\xff\x00",  # the timestamp ext
    b"\x81\x01\x02",  # a map with an int key
]


@st.composite
def garbage(draw, stream: Stream) -> Payload:
    """One payload on ``stream`` that must not decode, or may not: never anything but MessageError."""
    kind = draw(
        st.sampled_from(
            ["bytes", "msgpack", "header", "truncated", "trailing", "wrong_stream", "map"] + ["mutated"] * 8
        )
    )
    if kind == "bytes":
        return Payload(stream, draw(st.binary(max_size=300)), None, kind)
    if kind == "msgpack":
        return Payload(stream, _pack(draw(msgpack_values)), None, kind)
    if kind == "header":
        return Payload(stream, draw(st.sampled_from(LYING_HEADERS)), ("<payload>",), kind)
    if kind == "map":
        raw = draw(st.dictionaries(st.text(max_size=10), msgpack_values, max_size=8))
        raw.setdefault("schema", SCHEMA_VERSION)
        raw.setdefault("type", MESSAGE_TYPES[stream].__name__)
        return Payload(stream, _pack(raw), None, kind)
    if kind in ("truncated", "trailing"):
        good = draw(MESSAGES[stream]()).to_msgpack()
        if kind == "truncated":
            return Payload(stream, good[: draw(st.integers(0, len(good) - 1))], ("<payload>",), kind)
        return Payload(stream, good + draw(st.binary(min_size=1, max_size=8)), ("<payload>",), kind)
    if kind == "wrong_stream":
        other = draw(st.sampled_from([s for s in Stream if s is not stream]))
        return Payload(stream, draw(MESSAGES[other]()).to_msgpack(), ("type",), kind)
    return draw(mutated(stream))


def hostile(stream: Stream, **kwargs) -> st.SearchStrategy[Payload]:
    """Garbage and hostile-but-valid messages on ``stream``, about half each."""
    return st.one_of(garbage(stream), valid_payloads(stream, **kwargs))
