"""A fly-through in a video processor's layout through the whole pipeline, as a user's capture would go:
`sim sequence --clinical` writes the processor's frames, `bronchovo up --source images:...` finds the
field of view itself (--fov auto, the default) and every service works on the crop and its mask."""

import json

import numpy as np
import pytest

from services.detector.core import centres_inside
from shared.messages import Frame, FusedState, Heading, LumenTracks, Stream, VoPose
from shared.recording import iter_recorded
from tests.helpers import run_cli

pytestmark = pytest.mark.e2e


def test_a_clinical_layout_is_cropped_masked_and_tracked_through_every_service(tmp_path):
    seq = tmp_path / "clinical"
    made = run_cli(
        "sim", "sequence", "--seed", "7", "--duration", "4", "--clinical", "--out", str(seq), timeout=300
    )
    assert made.returncode == 0, made.stderr
    layout = json.loads((seq / "clinical_layout.json").read_text())
    out = tmp_path / "run.mcap"
    result = run_cli(
        "up",
        "--source", f"images:{seq / 'frames'}",
        "--intrinsics", str(seq / "intrinsics.json"),
        "--record", str(out),
        "--rate", "5",
        "--log-dir", str(tmp_path / "logs"),
        timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    by_stream: dict[Stream, list] = {s: [] for s in Stream}
    for _key, stream, payload, _log, _pub in iter_recorded(out):
        if stream is not None:
            by_stream[stream].append(payload)
    frames = [Frame.from_msgpack(p) for p in by_stream[Stream.FRAME]]
    assert len(frames) == 40
    # The crop is the layout's field of view (px of the processor frame), scaled to at most 256 x 256
    # valid pixels.
    x, y, w, h = layout["fov_bbox_xywh"]
    found = frames[0].roi_xywh
    edges = np.abs(np.array([found[0], found[1], found[0] + found[2], found[1] + found[3]])
                   - np.array([x, y, x + w, y + h]))  # fmt: skip
    assert edges.max() <= 3, (found, layout["fov_bbox_xywh"])
    mask = frames[0].valid_mask()
    assert mask is not None and 0.6 < (mask > 0).mean() < 0.95  # an octagon or circle in its box
    assert 0.97 * 256 * 256 < np.count_nonzero(mask) < 1.03 * 256 * 256
    by_seq = {f.seq: f for f in frames}
    lumens = [LumenTracks.from_msgpack(p) for p in by_stream[Stream.LUMENS]]
    boxes = [t.box_xyxy for m in lumens for t in m.tracks]
    assert len(boxes) > 20  # the shipped detector finds the lumens in the crop
    assert centres_inside(np.array(boxes), mask).all()  # and nothing on the black around it
    assert all((m.width, m.height) == (by_seq[m.seq].width, by_seq[m.seq].height) for m in lumens)
    headings = [Heading.from_msgpack(p) for p in by_stream[Stream.HEADING]]
    assert sum(h.valid for h in headings) > 20
    poses = [VoPose.from_msgpack(p) for p in by_stream[Stream.VO]]
    # At 5 fps the VO keeps up (a file's first frames are read ahead for the field of view, not
    # held back and sent in a burst).
    assert len(poses) >= 36 and sum(p.state.value == "tracking" for p in poses) > 20
    states = [FusedState.from_msgpack(p) for p in by_stream[Stream.STATE]]
    assert len(states) >= 30
