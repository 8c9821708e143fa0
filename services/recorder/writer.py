"""Writing streams to MCAP: one channel per key, msgpack payloads, short chunks, rotation.

A chunk is closed and flushed to the OS at least every ``flush_interval_s``, so
that a SIGKILL loses at most that much data (the kernel still writes what it
was given). The summary at the end of a file is written only on a clean close;
:mod:`shared.recording` reads files without one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from shared.errors import ConfigError
from shared.messages import SCHEMA_VERSION, Stream, field_docs
from shared.streams import STREAMS

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"


def schema_for(stream: Stream) -> tuple[str, bytes]:
    """A JSON Schema that documents a stream's msgpack map (a reader's guide, not a decoder)."""
    cls = STREAMS[stream].message
    title = f"bronchovo.{cls.__name__}"
    schema = {
        "title": title,
        "description": (cls.__doc__ or "").strip(),
        "type": "object",
        "x-bronchovo-schema-version": SCHEMA_VERSION,
        "properties": {
            "schema": {"const": SCHEMA_VERSION},
            "type": {"const": cls.__name__},
            **{name: {"description": doc} for name, doc in field_docs(cls).items()},
        },
    }
    return title, json.dumps(schema).encode()


@dataclasses.dataclass(frozen=True)
class RecordingOptions:
    chunk_bytes: int = 1 << 20
    flush_interval_s: float = 0.5
    max_bytes: int | None = None  # rotate when a file grows past this
    max_seconds: float | None = None  # rotate when a file is this old
    compression: str = "zstd"  # zstd, lz4 or none


def unused_path(path: Path) -> Path:
    """``path``, or ``stem.1.mcap``, ``stem.2.mcap`` ... if it exists: a recording is never overwritten.

    A recorder restarted after a crash (the launcher does that) keeps its flags, so the file the
    crashed one left, readable up to its last chunk, must survive the new one.
    """
    n = 0
    candidate = path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate


class RecordingWriter:
    """MCAP files at ``path`` (or ``stem_0000.mcap``, ``stem_0001.mcap`` ... when rotating)."""

    def __init__(
        self, path: str | Path, metadata: dict[str, str], options: RecordingOptions, clock=time.monotonic
    ) -> None:
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ConfigError(f"recording folder does not exist: {self.path.parent}")
        try:
            self._compression = CompressionType[options.compression.upper()]
        except KeyError:
            raise ConfigError(f"compression {options.compression!r}: use zstd, lz4 or none") from None
        self.metadata = metadata
        self.options = options
        self.clock = clock
        self.files: list[Path] = []
        self.messages_written = 0
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._opened_at = 0.0
        self._flushed_at = 0.0

    @property
    def rotating(self) -> bool:
        return self.options.max_bytes is not None or self.options.max_seconds is not None

    def _next_path(self) -> Path:
        path = self.path
        if self.rotating:
            path = path.with_name(f"{path.stem}_{len(self.files):04d}{path.suffix or '.mcap'}")
        free = unused_path(path)
        if free != path:
            log.warning("%s exists and is kept; recording to %s", path, free)
        return free

    def _writing(self) -> Writer:
        """The open file's writer, opening the next file first if none is."""
        return self._writer if self._writer is not None else self._open()

    def _open(self) -> Writer:
        path = self._next_path()
        try:
            self._file = open(path, "wb")  # noqa: SIM115 - lives until rotation or close
        except OSError as exc:
            raise ConfigError(f"cannot write recording {path}: {exc}") from None
        writer = self._writer = Writer(
            self._file, chunk_size=self.options.chunk_bytes, compression=self._compression
        )
        writer.start(profile="", library="bronchovo")
        writer.add_metadata("bronchovo", self.metadata)
        self._channels = {}
        self._schemas: dict[str, int] = {}
        self.files.append(path)
        self._opened_at = self._flushed_at = self.clock()
        log.info("recording to %s", path)
        return writer

    def _channel(self, writer: Writer, key: str, stream: Stream | None) -> int:
        channel = self._channels.get(key)
        if channel is None:
            schema_id = 0
            if stream is not None:
                name, data = schema_for(stream)
                schema_id = writer.register_schema(name, "jsonschema", data)
            channel = writer.register_channel(key, MESSAGE_ENCODING, schema_id)
            self._channels[key] = channel
        return channel

    def write_foxglove(self, message, log_time_ns: int, publish_time_ns: int) -> None:
        """A :class:`shared.foxglove_views.FoxgloveMessage`, on its own protobuf channel."""
        writer = self._writing()
        channel = self._channels.get(message.topic)
        if channel is None:
            schema = message.schema
            if schema.name not in self._schemas:
                self._schemas[schema.name] = writer.register_schema(schema.name, schema.encoding, schema.data)
            channel = writer.register_channel(message.topic, schema.encoding, self._schemas[schema.name])
            self._channels[message.topic] = channel
        writer.add_message(channel, log_time_ns, message.payload, publish_time_ns)
        self.messages_written += 1
        self.tick()

    def write(
        self, key: str, stream: Stream | None, payload: bytes, log_time_ns: int, publish_time_ns: int
    ) -> None:
        writer = self._writing()
        writer.add_message(self._channel(writer, key, stream), log_time_ns, payload, publish_time_ns)
        self.messages_written += 1
        self.tick()

    def tick(self) -> None:
        """Flush or rotate when due; call it regularly, also when nothing arrives."""
        if self._writer is None or self._file is None:
            return
        now = self.clock()
        opts = self.options
        too_big = opts.max_bytes is not None and self._file.tell() >= opts.max_bytes
        too_old = opts.max_seconds is not None and now - self._opened_at >= opts.max_seconds
        if too_big or too_old:
            self._finish()
        elif now - self._flushed_at >= opts.flush_interval_s:
            self._writer.flush()
            self._flushed_at = now

    def _finish(self) -> None:
        if self._writer is not None and self._file is not None:
            self._writer.finish()
            self._file.close()
            self._writer = self._file = None

    def close(self) -> None:
        self._finish()
