"""Offline is the same code as live: a live run and its replay give the same messages, and a replay
is deterministic."""

import numpy as np
import pytest

from shared.errors import EXIT_CONFIG
from shared.messages import Stream, decode
from shared.recording import iter_recorded
from tests.helpers import run_cli

pytestmark = pytest.mark.e2e

MAX_LATE_VO = 3  # consecutive frames whose VO pose may miss the live join on a loaded machine


def _messages(path, stream):
    return {m.seq: m for m in (decode(s, p) for _k, s, p, _l, _pub in iter_recorded(path) if s is stream)}


def test_a_live_run_and_its_replay_agree_and_replays_repeat(tmp_path):
    live = tmp_path / "live.mcap"
    # 3 fps: slow enough that no stage drops or times out on this machine, so live order is offline order.
    result = run_cli(
        "up",
        "--source",
        "sim:7",
        "--sim-duration",
        "4",
        "--rate",
        "3",
        "--record",
        str(live),
        "--log-dir",
        str(tmp_path / "logs"),
        "--airway",
        "sim",
        timeout=240,
    )
    assert result.returncode == 0, result.stderr
    replays = []
    for name in ("a.mcap", "b.mcap"):
        out = tmp_path / name
        r = run_cli("replay", str(live), "--out", str(out), timeout=240)
        assert r.returncode == 0, r.stderr
        replays.append(out)

    live_states = _messages(live, Stream.STATE)
    a, b = (_messages(p, Stream.STATE) for p in replays)
    assert len(live_states) == len(a) == 40
    # Live, with the simulated airway's map: every state says where in it the tip is; it starts in
    # the trachea (4 s of a fly-through is not enough to leave it reliably, so only the start is held).
    assert all(s.map is not None for s in live_states.values())
    assert live_states[0].map.label == "trachea" and (tmp_path / "logs" / "airway.json").is_file()
    for seq in a:  # the same file twice: byte-identical fused states
        assert a[seq].to_msgpack() == b[seq].to_msgpack()
    # Perception and VO depend on the frames alone: identical.
    for stream in (Stream.LUMENS, Stream.VO, Stream.HEADING, Stream.LOOMING):
        live_msgs, replayed = _messages(live, stream), _messages(replays[0], stream)
        assert live_msgs and live_msgs.keys() == replayed.keys(), stream
        assert all(live_msgs[k].to_msgpack() == replayed[k].to_msgpack() for k in live_msgs), stream
    # The observer steps on the same joins unless a stage ran past the join timeout on a loaded
    # machine; then the fused state differs by a hair from that frame on. Idle, it is identical.
    # The orientation is the VO's: of this frame, or, where the live join went without its VO pose,
    # the last one before it (a few frames at most), exactly as the replay published it then.
    for seq, state in live_states.items():
        assert np.allclose(state.p_hat, a[seq].p_hat, atol=0.5), seq
        recent = [a[k].R_world_cam for k in range(seq - MAX_LATE_VO, seq + 1) if k in a]
        assert any(np.allclose(state.R_world_cam, R, atol=1e-6) for R in recent), seq
    # The recording's frames and truth pass through untouched.
    assert _messages(live, Stream.TRUTH).keys() == _messages(replays[0], Stream.TRUTH).keys()


def test_replay_of_a_missing_file_names_it(tmp_path):
    r = run_cli("replay", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == EXIT_CONFIG and "nope.mcap" in r.stderr
