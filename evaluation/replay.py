"""``bronchovo replay FILE.mcap --out NEW.mcap``: re-run perception, VO and the observer on a recording.

The recorded frames (and truth) go through the offline pipeline into a new recording; :func:`replay`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from evaluation.offline import OfflinePipeline, PipelineFlags
from services.recorder.service import package_versions
from services.recorder.writer import RecordingOptions, RecordingWriter
from shared.errors import ConfigError
from shared.foxglove_views import FoxgloveView
from shared.messages import Stream, decode
from shared.recording import iter_recorded

PASSED_THROUGH = (Stream.FRAME, Stream.TRUTH)


def replay(source: str | Path, out: str | Path, flags: PipelineFlags | None = None) -> dict:
    """Replay ``source`` into ``out``; the counts of what was written, by stream.

    The recorded frames (and truth) go through the offline pipeline
    (``evaluation/offline.py``: the services' own cores, in live order) and
    everything lands in a new recording: the frames and truth byte for byte,
    freshly computed lumens, depth, heading, vo, looming and state, and their
    Foxglove views. Log and publish times are the frames' own stamps and no wall clock is read, so
    replaying the same file twice gives identical fused trajectories.
    """
    flags = flags or PipelineFlags()
    source, out = Path(source), Path(out)
    if source.resolve() == out.resolve():
        raise ConfigError(f"replay would overwrite its input: {source}")
    pipeline = OfflinePipeline(flags)
    settings = {"replay_of": str(source), "flags": dataclasses.asdict(flags)}
    metadata = {"config": json.dumps(settings), "versions": json.dumps(package_versions())}
    writer = RecordingWriter(out, metadata, RecordingOptions())
    counts: dict[str, int] = {}
    foxglove = FoxgloveView()
    base = ""

    def write(message, payload: bytes, stamp_ns: int) -> None:
        writer.write(f"{base}/{message.STREAM.value}", message.STREAM, payload, stamp_ns, stamp_ns)
        counts[message.STREAM.value] = counts.get(message.STREAM.value, 0) + 1
        for view in foxglove.convert(message):
            writer.write_foxglove(view, stamp_ns, stamp_ns)

    try:
        for key, stream, payload, _log_ns, publish_ns in iter_recorded(source):
            if stream not in PASSED_THROUGH:
                continue
            if not base:
                base = key.rsplit("/", 1)[0]  # keep the recording's own prefix and scope
            recorded = decode(stream, payload)  # passed on byte for byte; decoded once, for its view
            write(recorded, payload, publish_ns)
            if stream is Stream.FRAME:
                for message in pipeline.process(recorded):
                    write(message, message.to_msgpack(), message.stamp_ns)
        for _, message in pipeline.branch.finish():
            write(message, message.to_msgpack(), message.stamp_ns)
    finally:
        writer.close()
    if not counts.get("frame"):
        raise ConfigError(f"{source}: no frames to replay")
    return counts
