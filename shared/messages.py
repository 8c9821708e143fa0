"""The message schemas: one frozen dataclass per stream, versioned msgpack on the wire.

Conventions (written down here once, and tested in ``tests/shared``):

- Units are millimetres, radians and seconds; stamps are integer nanoseconds.
- Camera frame is OpenCV's: x right, y down, z forward. ``K`` is in pixels.
- ``T_world_cam`` maps camera coordinates to world coordinates (4x4, mm).
- Every derived message carries the ``seq`` and capture ``stamp_ns`` of the
  frame it was computed from, so that joins are exact and latency can be
  measured anywhere downstream.

The payload format is on :class:`Message`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Any, ClassVar, Self

import cv2
import msgpack
import numpy as np

from shared import codec
from shared.codec import (
    Array,
    Bool,
    Bytes,
    Enum,
    Float,
    Int,
    ListOf,
    Nested,
    Optional,
    Str,
    check,
    spec,
)
from shared.errors import MessageError

SCHEMA_VERSION = 1
# msgpack's own limits, so that a hostile header cannot make it allocate much.
_UNPACK_LIMITS = {
    "max_bin_len": codec.MAX_ARRAY_BYTES,
    "max_str_len": 64 * 1024,
    "max_array_len": 64 * 1024,
    "max_map_len": 1024,
    "max_ext_len": 0,
}


class Stream(enum.StrEnum):
    """The streams of a scope; the value is the last segment of the key."""

    FRAME = "frame"
    LUMENS = "lumens"
    DEPTH = "depth"
    HEADING = "heading"
    VO = "vo"
    LOOMING = "looming"
    STATE = "state"
    TRUTH = "truth"


class FrameEncoding(enum.StrEnum):
    BGR8 = "bgr8"
    JPEG = "jpeg"


class DepthEncoding(enum.StrEnum):
    FLOAT16 = "float16"  # value * scale_mm is depth in mm
    UINT16 = "uint16"  # value * scale_mm is depth in mm; 0 means no depth


class TrackingState(enum.StrEnum):
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"


class ObserverStatus(enum.StrEnum):
    INITIALIZING = "initializing"  # no vanishing direction seen yet
    OK = "ok"
    DEGRADED = "degraded"  # some inputs missing or stale; estimate coasts
    LOST = "lost"


class MapStatus(enum.StrEnum):
    OK = "ok"  # one branch holds most of the probability
    AMBIGUOUS = "ambiguous"  # the runner-up branch is close: say both
    LOST = "lost"  # no usable measurement lately; the estimate coasts and will relocalise


class TruthSource(enum.StrEnum):
    SIM = "sim"
    EM = "em"


_SEQ = Int(0, 2**63 - 1)
_STAMP = Int(0, 2**63 - 1)
_PX = Int(1, codec.MAX_DIM)
_MAT3 = Array(("float64",), (3, 3))
_MAT4 = Array(("float64",), (4, 4))
_VEC3 = Array(("float64",), (3,))


class Message:
    """Base of every message: versioned msgpack in, validated dataclass out.

    A payload is a msgpack map ``{"schema": SCHEMA_VERSION, "type": <name>, **fields}``.
    Decoding checks the version, the type and every field, and raises only
    :class:`shared.errors.MessageError`, which names the stream and the field.
    """

    STREAM: ClassVar[Stream]
    # Every message's first two fields (each subclass declares them as dataclass fields).
    seq: int
    stamp_ns: int

    def to_msgpack(self) -> bytes:
        body = codec.encode_fields(self)
        return msgpack.packb(
            {"schema": SCHEMA_VERSION, "type": type(self).__name__, **body}, use_bin_type=True
        )

    @classmethod
    def from_msgpack(cls, payload: bytes | bytearray | memoryview) -> Self:
        stream = cls.STREAM.value
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
        except Exception as exc:  # msgpack raises many types for corrupt input
            reason = f"not msgpack: {type(exc).__name__}: {codec.brief(str(exc))[1:-1]}"
            raise MessageError(stream, "<payload>", reason) from None
        if not isinstance(raw, dict):
            raise MessageError(stream, "<payload>", f"expected a map, got {type(raw).__name__}")
        version = raw.pop("schema", None)
        if type(version) is not int or version != SCHEMA_VERSION:  # True and 1.0 equal 1, and are not it
            raise MessageError(
                stream, "schema", f"version {codec.brief(version)}, this build reads {SCHEMA_VERSION}"
            )
        name = raw.pop("type", None)
        if name != cls.__name__:
            raise MessageError(stream, "type", f"{codec.brief(name)} where {cls.__name__} was expected")
        try:
            return codec.decode_fields(cls, raw)
        except codec.Bad as exc:
            raise MessageError(stream, exc.path or "<payload>", exc.reason) from None


# JPEG frame headers (SOFn) say the image size; DHT (C4), JPG (C8) and DAC (CC) share the range.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_JPEG_MAX_SEGMENTS = 1024


# A frame's mask is a two-level image: a few kB as PNG, whatever the size; this bounds a hostile one.
MAX_MASK_PNG_BYTES = 1 << 20
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, without decoding it; None if it is not a PNG."""
    if len(data) < 24 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def encode_mask_png(mask: np.ndarray) -> bytes:
    """A uint8 mask as the one-channel PNG a Frame carries (``valid_mask_png``)."""
    ok, buf = cv2.imencode(".png", np.where(np.asarray(mask) > 0, 255, 0).astype(np.uint8))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


@functools.lru_cache(maxsize=8)
def _decode_mask_png(data: bytes) -> np.ndarray | None:
    mask = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if mask is not None:
        mask = np.where(mask > 127, 255, 0).astype(np.uint8)
        mask.setflags(write=False)
    return mask


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, without decoding it; None if it has none.

    A JPEG says its size in a few bytes of header, and the decoder allocates
    what they say before it reads any pixel: a 600-byte file can claim
    16384x16384 (800 MB). So the header is read first and must agree with the
    frame's width and height. Only the segments before the header are walked,
    at most ``_JPEG_MAX_SEGMENTS`` of them.
    """
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    for _ in range(_JPEG_MAX_SEGMENTS):
        if i + 4 > n or data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # a fill byte before the marker
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # standalone markers carry no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, or the scan, before any frame header
            return None
        if marker in _JPEG_SOF:
            if i + 9 > n:
                return None
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            return None
        i += 2 + length
    return None


# Intrinsics no camera has: beyond these, K^-1 and the rays through it overflow or lose all precision.
MIN_FOCAL_PX, MAX_FOCAL_PX, MAX_OFFSET_PX = 1e-3, 1e6, 1e6


def _check_K(K: np.ndarray) -> None:
    check(K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1, "K", "last row must be [0, 0, 1]")
    check(K[0, 0] > 0 and K[1, 1] > 0, "K", "focal lengths must be positive")
    check(
        MIN_FOCAL_PX <= K[0, 0] <= MAX_FOCAL_PX and MIN_FOCAL_PX <= K[1, 1] <= MAX_FOCAL_PX,
        "K",
        f"focal lengths must lie in [{MIN_FOCAL_PX}, {MAX_FOCAL_PX:g}] px",
    )
    check(
        bool(np.all(np.abs([K[0, 1], K[0, 2], K[1, 2]]) <= MAX_OFFSET_PX)),
        "K",
        f"skew and principal point must lie within {MAX_OFFSET_PX:g} px",
    )


def _check_rotation(R: np.ndarray, name: str) -> None:
    # Entries of a rotation lie in [-1, 1]; checked first, so that R^T R of a hostile 1e300 cannot overflow.
    check(bool(np.all(np.abs(R) <= 1 + 1e-6)), name, "rotation block is not orthonormal")
    check(np.allclose(R.T @ R, np.eye(3), atol=1e-6), name, "rotation block is not orthonormal")
    check(np.linalg.det(R) > 0, name, "rotation block is a reflection")


def _check_rigid(T: np.ndarray, name: str) -> None:
    check(np.allclose(T[3], [0, 0, 0, 1]), name, "last row must be [0, 0, 0, 1]")
    _check_rotation(T[:3, :3], name)


@dataclasses.dataclass(frozen=True, eq=False)
class Frame(Message):
    """One camera image with its intrinsics."""

    STREAM: ClassVar[Stream] = Stream.FRAME

    seq: int = spec(_SEQ, "frame counter of the source, starting at 0")
    stamp_ns: int = spec(_STAMP, "capture time, ns (wall clock of the source, or the recording's)")
    width: int = spec(_PX, "image width, px")
    height: int = spec(_PX, "image height, px")
    encoding: FrameEncoding = spec(Enum(FrameEncoding), "how `data` holds the image")
    data: bytes = spec(Bytes(), "BGR8: height*width*3 bytes, row-major; JPEG: the file bytes")
    K: np.ndarray = spec(_MAT3, "camera intrinsics, px, 3x3, OpenCV convention")
    roi_xywh: np.ndarray | None = spec(
        Optional(Array(("int64",), (4,))),
        "when the source cropped the frame to its field of view: x, y, w, h of the crop, px of the "
        "frame as received (after --roi and undistortion); this frame is that crop, scaled down as a "
        "whole when it was larger than the source's --max-side",
        default=None,
    )
    valid_mask_png: bytes | None = spec(
        Optional(Bytes(MAX_MASK_PNG_BYTES)),
        "the valid image pixels (inside the field of view, off burnt-in overlays): a one-channel PNG "
        "of this frame's size, 255 valid, 0 not; absent means every pixel is valid",
        default=None,
    )

    def __post_init__(self) -> None:
        _check_K(self.K)
        if self.roi_xywh is not None:
            x, y, w, h = (int(v) for v in self.roi_xywh)
            check(x >= 0 and y >= 0, "roi_xywh", f"a crop at ({x}, {y}) starts outside the frame")
            # The frame is the crop, or the crop scaled down as a whole (the source's --max-side).
            same_shape = w > 0 and h > 0 and abs(w * self.height - h * self.width) <= max(w, h, 2) * 2
            check(
                same_shape and w >= self.width - 1 and h >= self.height - 1,
                "roi_xywh",
                f"a {w}x{h} crop for a {self.width}x{self.height} frame",
            )
        if self.valid_mask_png is not None:
            size = png_size(self.valid_mask_png)
            check(size is not None, "valid_mask_png", "not a PNG")
            assert size is not None  # check() raised otherwise
            check(
                size == (self.width, self.height),
                "valid_mask_png",
                f"a {size[0]}x{size[1]} mask for a {self.width}x{self.height} frame",
            )
        check(
            self.width * self.height * 3 <= codec.MAX_ARRAY_BYTES,
            "height",
            f"a {self.width}x{self.height} image exceeds {codec.MAX_ARRAY_BYTES} bytes decoded",
        )
        if self.encoding is FrameEncoding.BGR8:
            check(
                len(self.data) == self.width * self.height * 3,
                "data",
                f"{len(self.data)} bytes for a {self.width}x{self.height} BGR8 image",
            )
        else:
            size = jpeg_size(self.data)
            check(size is not None, "data", "not a JPEG with a frame header")
            assert size is not None  # check() raised otherwise
            # Transposed is allowed: the decoder turns an image by its EXIF orientation. Either way
            # the decoder allocates no more than the frame says, and image() checks what it got.
            check(
                size in ((self.width, self.height), (self.height, self.width)),
                "data",
                f"the JPEG header says {size[0]}x{size[1]}, the frame {self.width}x{self.height}",
            )

    @classmethod
    def from_image(
        cls,
        image_bgr: np.ndarray,
        *,
        seq: int,
        stamp_ns: int,
        K: np.ndarray,
        encoding: FrameEncoding = FrameEncoding.BGR8,
        jpeg_quality: int = 90,
        roi_xywh: np.ndarray | None = None,
        valid_mask_png: bytes | None = None,
    ) -> Frame:
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"expected an HxWx3 uint8 BGR image, got {image_bgr.shape} {image_bgr.dtype}")
        height, width = image_bgr.shape[:2]
        if encoding is FrameEncoding.JPEG:
            ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise ValueError("JPEG encoding failed")
            data = buf.tobytes()
        else:
            data = np.ascontiguousarray(image_bgr).tobytes()
        roi = None if roi_xywh is None else np.asarray(roi_xywh, dtype=np.int64)
        K = np.asarray(K, dtype=np.float64)
        return cls(seq, stamp_ns, width, height, encoding, data, K, roi, valid_mask_png)

    def valid_mask(self) -> np.ndarray | None:
        """The valid pixels (uint8 HxW, 255 valid, read-only), or None when every pixel is valid.

        A source sends the same mask with every frame of a run; it is decoded once per distinct mask.
        """
        if self.valid_mask_png is None:
            return None
        mask = _decode_mask_png(self.valid_mask_png)
        if mask is None or mask.shape != (self.height, self.width):
            raise MessageError(self.STREAM.value, "valid_mask_png", "does not decode to the frame's size")
        return mask

    def image(self) -> np.ndarray:
        """The image as HxWx3 uint8 BGR; raises MessageError if a JPEG does not decode.

        A JPEG is decoded once per message and kept (a consumer may ask more than once).
        """
        cached = self.__dict__.get("_image")
        if cached is not None:
            return cached
        image: np.ndarray | None
        if self.encoding is FrameEncoding.BGR8:
            image = np.frombuffer(self.data, np.uint8).reshape(self.height, self.width, 3)
        else:
            image = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
            if image is None or image.shape[:2] != (self.height, self.width):
                raise MessageError(self.STREAM.value, "data", "JPEG does not decode to the stated size")
        self.__dict__["_image"] = image  # a cache, not a field: frozen still holds for the message
        return image


@dataclasses.dataclass(frozen=True, eq=False)
class LumenTrack:
    track_id: int = spec(Int(0, 2**31 - 1), "SORT track id, unique within one detector run")
    box_xyxy: np.ndarray = spec(Array(("float64",), (4,)), "x1, y1, x2, y2 in px, image coordinates")
    score: float = spec(Float(0.0, 1.0), "detector confidence of the latest matched detection")
    class_id: int = spec(Int(0, 1023), "detector class; 0 is lumen")

    def __post_init__(self) -> None:
        x1, y1, x2, y2 = self.box_xyxy
        check(x2 >= x1 and y2 >= y1, "box_xyxy", "expects x2 >= x1 and y2 >= y1")


@dataclasses.dataclass(frozen=True, eq=False)
class LumenTracks(Message):
    """The tracked lumens of one frame."""

    STREAM: ClassVar[Stream] = Stream.LUMENS

    seq: int = spec(_SEQ, "seq of the frame these come from")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    width: int = spec(_PX, "width of that frame, px (boxes may extend past it)")
    height: int = spec(_PX, "height of that frame, px")
    tracks: tuple[LumenTrack, ...] = spec(ListOf(Nested(LumenTrack), 256), "confirmed tracks")


@dataclasses.dataclass(frozen=True, eq=False)
class DepthMap(Message):
    """Dense depth along the optical axis (z), in mm once scaled."""

    STREAM: ClassVar[Stream] = Stream.DEPTH

    seq: int = spec(_SEQ, "seq of the frame this comes from")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    encoding: DepthEncoding = spec(Enum(DepthEncoding), "dtype of `data`")
    scale_mm: float = spec(Float(1e-9, 1e9), "mm per unit of `data`")
    data: np.ndarray = spec(Array(("float16", "uint16"), (None, None)), "HxW depth in units of scale_mm")

    def __post_init__(self) -> None:
        check(self.data.dtype.name == self.encoding.value, "data", "dtype differs from encoding")

    @classmethod
    def from_mm(
        cls, depth_mm: np.ndarray, *, seq: int, stamp_ns: int, encoding: DepthEncoding, scale_mm: float = 1.0
    ) -> DepthMap:
        scaled = np.asarray(depth_mm, dtype=np.float64) / scale_mm
        if encoding is DepthEncoding.UINT16:
            data = np.clip(np.rint(scaled), 0, np.iinfo(np.uint16).max).astype(np.uint16)
        else:
            data = np.clip(scaled, 0, np.finfo(np.float16).max).astype(np.float16)
        return cls(seq, stamp_ns, encoding, scale_mm, data)

    def depth_mm(self) -> np.ndarray:
        """Depth in mm as HxW float32."""
        return self.data.astype(np.float32) * np.float32(self.scale_mm)


@dataclasses.dataclass(frozen=True, eq=False)
class Heading(Message):
    """The vanishing-point heading of one frame, from its lumens and depth."""

    STREAM: ClassVar[Stream] = Stream.HEADING

    seq: int = spec(_SEQ, "seq of the frame this comes from")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    valid: bool = spec(Bool(), "False when no lumen gave a usable ray")
    d_cam: np.ndarray = spec(_VEC3, "unit vanishing direction in the camera frame")
    d_world: np.ndarray | None = spec(
        Optional(_VEC3), "the same direction in the world frame, when an orientation is known"
    )
    theta: float = spec(Float(), "bend angle, rad, from d_cam as the paper defines it")
    phi: float = spec(Float(), "twist angle, rad, from d_cam as the paper defines it")
    rays_cam: np.ndarray = spec(Array(("float64",), (None, 3)), "Nx3 unit rays, one per lumen")
    weights: np.ndarray = spec(Array(("float64",), (None,)), "N ray weights, 1/(eps+median depth)")
    track_ids: np.ndarray = spec(Array(("int64",), (None,)), "N lumen track ids, matching rays")
    lead_track_id: int | None = spec(
        Optional(Int(0, 2**31 - 1)),
        "the track id of the lumen the scope is going into (nearest the optical axis), one of "
        "track_ids; absent when no lumen gave a ray",
        default=None,
    )
    half_angles_rad: np.ndarray | None = spec(
        Optional(Array(("float64",), (None,))),
        "N angular half-extents of the lumens' boxes, rad, matching rays (half the angle between the "
        "rays through the midpoints of opposite sides, the wider pair): with the airway map's radius, "
        "how far each opening is; absent from producers before it",
        default=None,
    )

    def __post_init__(self) -> None:
        n = len(self.rays_cam)
        check(len(self.weights) == n, "weights", f"{len(self.weights)} weights for {n} rays")
        check(len(self.track_ids) == n, "track_ids", f"{len(self.track_ids)} ids for {n} rays")
        if self.half_angles_rad is not None:
            check(
                len(self.half_angles_rad) == n, "half_angles_rad", f"{len(self.half_angles_rad)} for {n} rays"
            )
        if self.lead_track_id is not None:
            check(self.lead_track_id in self.track_ids, "lead_track_id", "must be one of track_ids")
        if self.valid:
            check(abs(np.linalg.norm(self.d_cam) - 1) < 1e-6, "d_cam", "must be a unit vector")


@dataclasses.dataclass(frozen=True, eq=False)
class VoPose(Message):
    """One visual-odometry pose; scale is the VO's own, not mm, until fused."""

    STREAM: ClassVar[Stream] = Stream.VO

    seq: int = spec(_SEQ, "seq of the frame this comes from")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    T_world_cam: np.ndarray = spec(_MAT4, "4x4 camera-to-world pose, VO units")
    state: TrackingState = spec(Enum(TrackingState), "whether the pose is tracked")
    n_inliers: int = spec(Int(0, 10**7), "RANSAC inliers of the last motion estimate")
    backend: str = spec(Str(32), "which VO produced it: orb, sift, flow")

    def __post_init__(self) -> None:
        _check_rigid(self.T_world_cam, "T_world_cam")


@dataclasses.dataclass(frozen=True, eq=False)
class Looming(Message):
    """The looming speed cue of one frame pair."""

    STREAM: ClassVar[Stream] = Stream.LOOMING

    seq: int = spec(_SEQ, "seq of the later frame of the pair")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    rho_dot_median: float = spec(Float(), "the paper's cue: median radial speed, px/s; > 0 on insertion")
    rho_rate_median: float = spec(Float(), "median rho_dot / rho, 1/s (= v_z / Z)")
    speed_mm_s: float | None = spec(
        Optional(Float()), "depth-aware cue: v_z from the motion field and the depth map, mm/s"
    )
    n_features: int = spec(Int(0, 10**7), "tracked features the median is over")
    valid: bool = spec(Bool(), "False when too few features were tracked")


@dataclasses.dataclass(frozen=True, eq=False)
class Innovations:
    """The observer's error terms on one step (the paper's innovations)."""

    e_p: np.ndarray = spec(_VEC3, "p_m - p_hat, mm, world frame (zero when p_m was absent)")
    e_par: float = spec(Float(), "along-track error d_hat . e_p, mm")
    e_perp: np.ndarray = spec(_VEC3, "cross-track error, mm, world frame")
    e_d: np.ndarray = spec(_VEC3, "d_hat x d_m, world frame (zero when d_m was absent)")
    r_v: float = spec(Float(), "scaled speed residual v_tilde - kappa_hat v_hat")


@dataclasses.dataclass(frozen=True, eq=False)
class MapPose:
    """Where the tip is in the airway map (``--airway``): the map-aided estimator's answer."""

    T_map_cam: np.ndarray = spec(_MAT4, "camera-to-map pose, mm, in the map's own frame (e.g. the CT's LPS)")
    branch_id: int = spec(Int(0, 10**6), "the map branch holding most of the probability")
    label: str = spec(Str(64), "anatomical label: trachea, RMB, LMB, BI, a lobar bronchus, or a path code")
    lobe: str = spec(Str(64), "trachea, RMB, LMB, BI or the lobe: RUL, RML, RLL, LUL, LLL")
    generation: int = spec(Int(0, 1000), "branch generation, the trachea 0")
    s_mm: float = spec(Float(), "distance along the branch from its start, mm")
    confidence: float = spec(Float(0.0, 1.0), "probability of branch_id")
    runner_up_id: int | None = spec(Optional(Int(0, 10**6)), "the next most probable branch, if any")
    runner_up_label: str | None = spec(Optional(Str(64)), "its label")
    runner_up_confidence: float = spec(Float(0.0, 1.0), "its probability (0 without one)")
    status: MapStatus = spec(Enum(MapStatus), "ok, ambiguous (say the runner-up too) or lost")
    target_distance_mm: float | None = spec(
        Optional(Float(0.0)), "along the airway to the --target, mm (None without one)"
    )
    target_path: np.ndarray = spec(
        Array(("int64",), (None,)), "branch ids from here to the target's branch (empty without one)"
    )

    def __post_init__(self) -> None:
        _check_rigid(self.T_map_cam, "T_map_cam")


@dataclasses.dataclass(frozen=True, eq=False)
class FusedState(Message):
    """The observer's fused tip state."""

    STREAM: ClassVar[Stream] = Stream.STATE

    seq: int = spec(_SEQ, "seq of the newest frame that contributed")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    p_hat: np.ndarray = spec(_VEC3, "tip position, mm, world frame")
    phi: float = spec(Float(), "twist angle of d_hat, rad")
    theta: float = spec(Float(), "bend angle of d_hat, rad")
    d_hat: np.ndarray = spec(_VEC3, "unit forward axis, world frame")
    R_world_cam: np.ndarray = spec(
        _MAT3, "camera orientation, world frame: the VO's (its last one while the VO is lost)"
    )
    v_hat: float = spec(Float(), "insertion speed, mm/s")
    kappa_hat: float = spec(Float(), "scale of the looming cue, v_tilde = kappa v")
    innovations: Innovations = spec(Nested(Innovations), "error terms of this step")
    status: ObserverStatus = spec(Enum(ObserverStatus), "health of the estimate")
    map: MapPose | None = spec(
        Optional(Nested(MapPose)), "the tip in the airway map, when the observer has one", default=None
    )

    def __post_init__(self) -> None:
        _check_rotation(self.R_world_cam, "R_world_cam")
        check(abs(np.linalg.norm(self.d_hat) - 1) < 1e-6, "d_hat", "must be a unit vector")

    def T_world_cam(self) -> np.ndarray:
        """The fused camera pose: position p_hat, orientation R_world_cam."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_world_cam, self.p_hat
        return T


@dataclasses.dataclass(frozen=True, eq=False)
class TruthPose(Message):
    """A reference pose from the simulator or an EM tracker; only evaluation reads it."""

    STREAM: ClassVar[Stream] = Stream.TRUTH

    seq: int = spec(_SEQ, "seq of the frame it belongs to")
    stamp_ns: int = spec(_STAMP, "stamp_ns of that frame")
    T_world_cam: np.ndarray = spec(_MAT4, "4x4 camera-to-world pose, mm")
    source: TruthSource = spec(Enum(TruthSource), "where the pose comes from")

    def __post_init__(self) -> None:
        _check_rigid(self.T_world_cam, "T_world_cam")


MESSAGE_TYPES: dict[Stream, type[Message]] = {
    cls.STREAM: cls for cls in (Frame, LumenTracks, DepthMap, Heading, VoPose, Looming, FusedState, TruthPose)
}


def decode(stream: Stream, payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of ``stream``; raises MessageError naming stream and field."""
    return MESSAGE_TYPES[stream].from_msgpack(payload)


def parse_streams(text: str) -> tuple[Stream, ...]:
    """``"frame,truth"`` -> (Stream.FRAME, Stream.TRUTH); an unknown name is a ConfigError."""
    from shared.errors import ConfigError

    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in Stream._value2member_map_]
    if unknown:
        raise ConfigError(f"unknown streams {unknown}; streams are {[s.value for s in Stream]}")
    return tuple(Stream(n) for n in names)


def field_docs(cls: type) -> dict[str, str]:
    """Each field's documentation (unit, shape, frame), e.g. for the README or an API."""
    return {f.name: f.metadata["doc"] for f in dataclasses.fields(cls)}


def to_plain(obj: Any) -> Any:
    """A JSON-friendly view of a message (arrays as lists, enums as values)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, bytes):
        return f"<{len(obj)} bytes>"
    return obj
