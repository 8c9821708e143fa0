"""Reading recordings back, including ones cut short by a crash (no summary, a torn chunk)."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from shared.errors import BronchovoError, ConfigError
from shared.messages import Stream

log = logging.getLogger(__name__)


class RecordingError(BronchovoError):
    """A file that is not an MCAP recording."""


def _stream_of(topic: str) -> Stream | None:
    if topic.startswith("/"):
        return None  # a Foxglove view (shared/foxglove_views.py), not a bronchovo stream
    try:
        return Stream(topic.rsplit("/", 1)[-1])
    except ValueError:
        return None


@dataclasses.dataclass
class ReadResult:
    """What a tolerant read found besides the messages."""

    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    channels: dict[int, str] = dataclasses.field(default_factory=dict)
    truncated: bool = False
    error: str = ""


def iter_records(path: str | Path, result: ReadResult | None = None) -> Iterator[tuple[str, bytes, int, int]]:
    """(topic, payload, log_time_ns, publish_time_ns) in file order, up to the last readable record.

    A file cut short ends the iteration with ``result.truncated`` set instead of raising.
    """
    path = Path(path)
    result = result if result is not None else ReadResult()
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed in finally
    except FileNotFoundError:
        raise ConfigError(f"recording not found: {path}") from None
    try:
        reader = StreamReader(stream, skip_magic=False, emit_chunks=False)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:  # mcap, zstd and lz4 each raise their own types on a torn file
                if isinstance(exc, McapError) and not result.channels and not result.metadata:
                    raise RecordingError(f"{path} is not a readable MCAP file: {exc}") from None
                result.truncated, result.error = True, f"{type(exc).__name__}: {exc}"
                return
            if isinstance(record, Channel):
                result.channels[record.id] = record.topic
            elif isinstance(record, Metadata):
                result.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                topic = result.channels.get(record.channel_id)
                if topic is not None:
                    yield topic, record.data, record.log_time, record.publish_time
    finally:
        stream.close()


def iter_recorded(
    path: str | Path, result: ReadResult | None = None
) -> Iterator[tuple[str, Stream | None, bytes, int, int]]:
    """Like :func:`iter_records`, with each topic's stream (None for a key that is no stream)."""
    for topic, payload, log_ns, publish_ns in iter_records(path, result):
        yield topic, _stream_of(topic), payload, log_ns, publish_ns
