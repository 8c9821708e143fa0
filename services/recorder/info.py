"""``bronchovo record info FILE``: channels, counts, time span and rates of a recording."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from shared.recording import ReadResult, iter_records


@dataclasses.dataclass
class ChannelInfo:
    topic: str
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


def recording_info(path: str | Path) -> dict[str, Any]:
    result = ReadResult()
    channels: dict[str, ChannelInfo] = {}
    for topic, payload, log_ns, _publish_ns in iter_records(path, result):
        info = channels.get(topic)
        if info is None:
            info = channels[topic] = ChannelInfo(topic, first_ns=log_ns)
        info.count += 1
        info.bytes += len(payload)
        info.last_ns = log_ns
    starts = [c.first_ns for c in channels.values()]
    ends = [c.last_ns for c in channels.values()]
    return {
        "path": str(path),
        "messages": sum(c.count for c in channels.values()),
        "start_ns": min(starts, default=0),
        "end_ns": max(ends, default=0),
        "duration_s": (max(ends) - min(starts)) / 1e9 if channels else 0.0,
        "truncated": result.truncated,
        "truncation": result.error,
        "metadata": result.metadata,
        "channels": {
            t: {
                "count": c.count,
                "bytes": c.bytes,
                "rate_hz": round(c.rate_hz, 3),
                "first_ns": c.first_ns,
                "last_ns": c.last_ns,
            }
            for t, c in sorted(channels.items())
        },
    }


def format_info(info: dict[str, Any]) -> str:
    lines = [
        f"file:      {info['path']}",
        f"messages:  {info['messages']}",
        f"duration:  {info['duration_s']:.3f} s",
    ]
    if info["truncated"]:
        lines.append(f"truncated: yes, read up to the last complete chunk ({info['truncation']})")
    else:
        lines.append("truncated: no")
    lines.append("channels:")
    width = max((len(t) for t in info["channels"]), default=5)
    for topic, c in info["channels"].items():
        lines.append(
            f"  {topic:<{width}}  {c['count']:>8} msgs  {c['bytes'] / 1e6:>9.2f} MB  {c['rate_hz']:>8.2f} Hz"
        )
    return "\n".join(lines)
