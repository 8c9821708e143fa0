"""Field specifications that encode to and validate from msgpack.

Every message in :mod:`shared.messages` is a frozen dataclass whose fields
carry one of these specs in their metadata. The specs do all the checking:
type, range, shape, dtype, finiteness and size. A message type therefore never
writes its own decoder, and every decode error names the stream and the field.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import reprlib
from collections.abc import Sequence
from typing import Any

import numpy as np

# Limits that a well-formed message never comes near and that bound what a
# hostile one can make a decoder allocate.
MAX_ARRAY_BYTES = 64 * 1024 * 1024  # a 4K BGR frame is 25 MB
MAX_STRING_CHARS = 1024
MAX_LIST_ITEMS = 1024
MAX_DIM = 16384


class _BriefRepr(reprlib.Repr):
    def repr_bytes(self, x: bytes, level: int) -> str:
        return f"<{len(x)} bytes>"


_brief = _BriefRepr()
_brief.maxlevel, _brief.maxstring, _brief.maxother, _brief.maxlong = 2, 48, 48, 24
_brief.maxlist = _brief.maxdict = _brief.maxtuple = 4


def brief(value: Any) -> str:
    """A short repr for an error message: a hostile payload must not get its 64 KiB string into a log line."""
    return _brief.repr(value)


class Bad(Exception):
    """Raised inside decoding; carries the path below the field that raised it.

    Specs raise it without knowing where they are, which keeps the good path
    free of bookkeeping; :func:`decode_fields` prepends field names on the way
    up and the message layer turns it into a MessageError naming the stream.
    """

    def __init__(self, reason: str, path: str = "") -> None:
        self.reason = reason
        self.path = path
        super().__init__(reason)

    def under(self, name: str) -> Bad:
        return Bad(self.reason, f"{name}.{self.path}" if self.path else name)


class Spec:
    """How one field is written to msgpack and checked on the way back."""

    def encode(self, value: Any) -> Any:
        return value

    def decode(self, raw: Any) -> Any:
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Int(Spec):
    lo: int = 0
    hi: int = 2**63 - 1

    def decode(self, raw: Any) -> int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise Bad(f"expected int, got {type(raw).__name__}")
        if not self.lo <= raw <= self.hi:
            raise Bad(f"{raw} outside [{self.lo}, {self.hi}]")
        return raw


@dataclasses.dataclass(frozen=True)
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf

    def encode(self, value: Any) -> float:
        return float(value)

    def decode(self, raw: Any) -> float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise Bad(f"expected float, got {type(raw).__name__}")
        value = float(raw)
        if not math.isfinite(value):
            raise Bad(f"not finite: {value}")
        if not self.lo <= value <= self.hi:
            raise Bad(f"{value} outside [{self.lo}, {self.hi}]")
        return value


@dataclasses.dataclass(frozen=True)
class Bool(Spec):
    def decode(self, raw: Any) -> bool:
        if not isinstance(raw, bool):
            raise Bad(f"expected bool, got {type(raw).__name__}")
        return raw


@dataclasses.dataclass(frozen=True)
class Str(Spec):
    max_chars: int = MAX_STRING_CHARS

    def decode(self, raw: Any) -> str:
        if not isinstance(raw, str):
            raise Bad(f"expected str, got {type(raw).__name__}")
        if len(raw) > self.max_chars:
            raise Bad(f"string of {len(raw)} chars exceeds {self.max_chars}")
        return raw


@dataclasses.dataclass(frozen=True)
class Bytes(Spec):
    max_bytes: int = MAX_ARRAY_BYTES

    def decode(self, raw: Any) -> bytes:
        if not isinstance(raw, bytes):
            raise Bad(f"expected bytes, got {type(raw).__name__}")
        if len(raw) > self.max_bytes:
            raise Bad(f"{len(raw)} bytes exceeds {self.max_bytes}")
        return raw


@dataclasses.dataclass(frozen=True)
class Enum(Spec):
    cls: type[enum.Enum]

    def encode(self, value: Any) -> Any:
        return value.value

    def decode(self, raw: Any) -> enum.Enum:
        try:
            return self.cls(raw)
        except (ValueError, TypeError):
            allowed = ", ".join(repr(m.value) for m in self.cls)
            raise Bad(f"{brief(raw)} is not one of {allowed}") from None


@dataclasses.dataclass(frozen=True)
class Array(Spec):
    """An ndarray with allowed dtypes and a shape pattern (None: any length).

    Arrays travel as ``{"dtype": "<f8", "shape": [3, 3], "data": <bytes>}``, in
    little-endian byte order whatever the host, so a recording is portable.
    """

    dtypes: tuple[str, ...]
    shape: tuple[int | None, ...]
    finite: bool = True
    max_bytes: int = MAX_ARRAY_BYTES
    # Derived from dtypes in __post_init__: the accepted wire dtype strings, little-endian.
    _wire_dtypes: frozenset[str] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        wire = frozenset(np.dtype(d).newbyteorder("<").str for d in self.dtypes)
        object.__setattr__(self, "_wire_dtypes", wire)

    def encode(self, value: Any) -> dict[str, Any]:
        array = np.asarray(value)
        little = array.astype(array.dtype.newbyteorder("<"), copy=False)
        return {
            "dtype": little.dtype.str,
            "shape": list(little.shape),
            "data": np.ascontiguousarray(little).tobytes(),
        }

    def decode(self, raw: Any) -> np.ndarray:
        if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
            raise Bad("expected an array map with dtype, shape and data")
        dtype_str, shape, data = raw["dtype"], raw["shape"], raw["data"]
        if dtype_str not in self._wire_dtypes:
            raise Bad(f"dtype {brief(dtype_str)} is not one of {self.dtypes} (little-endian)")
        dtype = np.dtype(dtype_str)
        if not isinstance(shape, list) or len(shape) != len(self.shape):
            raise Bad(f"expected {len(self.shape)} dimensions, got {brief(shape)}")
        for i, (got, want) in enumerate(zip(shape, self.shape, strict=True)):
            if isinstance(got, bool) or not isinstance(got, int) or not 0 <= got <= MAX_DIM:
                raise Bad(f"bad length {brief(got)} in dimension {i}")
            if want is not None and got != want:
                raise Bad(f"shape {shape} does not match {list(self.shape)}")
        if not isinstance(data, bytes):
            raise Bad("array data must be bytes")
        expected = math.prod(shape) * dtype.itemsize
        if expected > self.max_bytes:
            raise Bad(f"{expected} bytes exceeds {self.max_bytes}")
        if len(data) != expected:
            raise Bad(f"{len(data)} data bytes for shape {shape} of {dtype.name}")
        array = np.frombuffer(data, dtype=dtype).reshape(shape)
        if self.finite and array.dtype.kind == "f" and not np.isfinite(array).all():
            raise Bad("contains NaN or inf")
        return array


@dataclasses.dataclass(frozen=True)
class Optional(Spec):
    inner: Spec

    def encode(self, value: Any) -> Any:
        return None if value is None else self.inner.encode(value)

    def decode(self, raw: Any) -> Any:
        return None if raw is None else self.inner.decode(raw)


@dataclasses.dataclass(frozen=True)
class Nested(Spec):
    """A dataclass whose own fields carry specs."""

    cls: type

    def encode(self, value: Any) -> dict[str, Any]:
        return encode_fields(value)

    def decode(self, raw: Any) -> Any:
        return decode_fields(self.cls, raw)


@dataclasses.dataclass(frozen=True)
class ListOf(Spec):
    item: Spec
    max_items: int = MAX_LIST_ITEMS

    def encode(self, value: Sequence[Any]) -> list[Any]:
        return [self.item.encode(v) for v in value]

    def decode(self, raw: Any) -> tuple[Any, ...]:
        if not isinstance(raw, list):
            raise Bad(f"expected list, got {type(raw).__name__}")
        if len(raw) > self.max_items:
            raise Bad(f"{len(raw)} items exceeds {self.max_items}")
        out = []
        for i, v in enumerate(raw):
            try:
                out.append(self.item.decode(v))
            except Bad as exc:
                raise exc.under(str(i)) from None
        return tuple(out)


class InvalidField(ValueError):
    """A cross-field check in a message's ``__post_init__`` failed."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


def check(condition: bool | np.bool_, field: str, reason: str) -> None:
    if not condition:
        raise InvalidField(field, reason)


def spec(s: Spec, doc: str, **kwargs: Any) -> Any:
    """A dataclass field with its codec spec and its documentation (unit, shape, frame)."""
    return dataclasses.field(metadata={"spec": s, "doc": doc}, **kwargs)


@functools.cache
def _specs(cls: type) -> tuple[tuple[str, Spec], ...]:
    return tuple((f.name, f.metadata["spec"]) for f in dataclasses.fields(cls))


@functools.cache
def _absent_allowed(cls: type) -> frozenset[str]:
    """Fields a payload may leave out: Optional ones whose default is None (added to a schema after
    recordings were made with it, so those recordings still read)."""
    return frozenset(
        f.name
        for f in dataclasses.fields(cls)
        if isinstance(f.metadata["spec"], Optional) and f.default is None
    )


def encode_fields(obj: Any) -> dict[str, Any]:
    cls: type = type(obj)
    return {name: s.encode(getattr(obj, name)) for name, s in _specs(cls)}


def decode_fields(cls: type, raw: Any) -> Any:
    """An instance of ``cls`` from its msgpack map; raises :class:`Bad` with the field path."""
    if not isinstance(raw, dict):
        raise Bad(f"expected a map, got {type(raw).__name__}")
    specs = _specs(cls)
    optional = _absent_allowed(cls)
    if any(name not in raw for name, _ in specs if name not in optional) or any(
        k not in dict(specs) for k in raw
    ):
        missing = [name for name, _ in specs if name not in raw and name not in optional]
        if missing:
            raise Bad("missing", missing[0])
        unknown = sorted(str(k) for k in raw if k not in dict(specs))
        raise Bad(f"unknown fields {brief(unknown)}")
    values = {}
    for name, s in specs:
        if name not in raw:  # an Optional field added later: a message from before it means None
            continue
        try:
            values[name] = s.decode(raw[name])
        except Bad as exc:
            raise exc.under(name) from None
    try:
        return cls(**values)
    except InvalidField as exc:  # cross-field checks in __post_init__
        raise Bad(exc.reason, exc.field) from None
