"""The detector and depth services as real processes over Zenoh, on a simulated fly-through."""

import pytest

from shared.messages import DepthMap, Frame, Heading, LumenTracks, Stream
from shared.recording import iter_recorded
from tests.helpers import run_cli

pytestmark = pytest.mark.e2e


def test_lumens_depth_and_heading_follow_every_frame_they_come_from(tmp_path):
    out = tmp_path / "perception.mcap"
    result = run_cli(
        "up",
        "--source",
        "sim:7",
        "--only",
        "source,detector,depth,recorder",
        "--record",
        str(out),
        "--rate",
        "5",
        "--sim-duration",
        "4",
        "--log-dir",
        str(tmp_path / "logs"),
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    by_stream: dict[Stream, list] = {s: [] for s in Stream}
    for _key, stream, payload, _log, _pub in iter_recorded(out):
        if stream is not None:  # the Foxglove views have no stream
            by_stream[stream].append(payload)
    frames = [Frame.from_msgpack(p) for p in by_stream[Stream.FRAME]]
    lumens = [LumenTracks.from_msgpack(p) for p in by_stream[Stream.LUMENS]]
    depths = [DepthMap.from_msgpack(p) for p in by_stream[Stream.DEPTH]]
    headings = [Heading.from_msgpack(p) for p in by_stream[Stream.HEADING]]
    stamps = {f.seq: f.stamp_ns for f in frames}
    assert len(frames) == 40
    # At 5 fps both services keep up on this machine; each output names its frame exactly.
    assert len(lumens) >= 36 and len(depths) >= 36 and len(headings) >= 30
    for message in lumens + depths + headings:
        assert stamps[message.seq] == message.stamp_ns
    assert sum(len(m.tracks) for m in lumens) > 20  # the trained detector finds lumens
    assert sum(h.valid for h in headings) > 20
    assert all(d.depth_mm().shape == (256, 256) for d in depths)
