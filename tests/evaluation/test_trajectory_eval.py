import json

import numpy as np

from bronchovo.cli import main as cli
from evaluation.trajectory_eval import associate_by_seq, score
from services.recorder.writer import RecordingOptions, RecordingWriter
from shared.errors import EXIT_CONFIG
from shared.messages import FusedState, Innovations, ObserverStatus, Stream, TruthPose, TruthSource
from shared.trajectory import Trajectory, write_tum
from tests.helpers import trajectory_cases


def _tum_pair(tmp_path, jitter_s=0.004):
    _, T_ref, T_est = trajectory_cases()[0]
    t = np.arange(len(T_ref)) * 0.1
    write_tum(tmp_path / "ref.tum", Trajectory(t, T_ref))
    write_tum(tmp_path / "est.tum", Trajectory(t + jitter_s, T_est))
    return tmp_path / "est.tum", tmp_path / "ref.tum"


def test_eval_scores_tum_files_writes_json_and_plots(tmp_path, capsys):
    est, ref = _tum_pair(tmp_path)
    out, png = tmp_path / "scores.json", tmp_path / "plot.png"
    assert cli(["eval", "--est", str(est), "--ref", str(ref), "--json", str(out), "--plot", str(png)]) == 0
    scores = json.loads(out.read_text())
    assert scores["poses"]["associated"] == 150
    assert scores["ate_mm"]["rmse"] > 0 and scores["rpe"]["pairs"] == 14
    assert "ATE rmse" in capsys.readouterr().out
    assert png.stat().st_size > 20_000


def test_eval_tolerance_and_bad_paths_are_clear(tmp_path, capsys):
    est, ref = _tum_pair(tmp_path, jitter_s=0.05)
    assert cli(["eval", "--est", str(est), "--ref", str(ref)]) == 1
    assert "associate within 0.02 s" in capsys.readouterr().err
    assert cli(["eval", "--est", str(est), "--ref", str(ref), "--max-diff", "0.06"]) == 0
    assert cli(["eval", "--est", str(tmp_path / "missing.tum"), "--ref", str(ref)]) == EXIT_CONFIG
    assert "missing.tum" in capsys.readouterr().err


def _state(seq, p, R):
    d = R[:, 2]
    zeros = np.zeros(3)
    return FusedState(
        seq,
        seq * 100_000_000,
        p,
        0.0,
        0.0,
        d,
        R,
        1.0,
        1.0,
        Innovations(zeros, 0.0, zeros, zeros, 0.0),
        ObserverStatus.OK,
    )


def test_eval_reads_a_recording_and_joins_by_seq(tmp_path):
    _, T_ref, T_est = trajectory_cases()[1]
    path = tmp_path / "run.mcap"
    writer = RecordingWriter(path, {}, RecordingOptions())
    for seq in range(len(T_ref)):
        stamp = seq * 100_000_000
        truth = TruthPose(seq, stamp, T_ref[seq], TruthSource.SIM)
        writer.write("bronchovo/x/truth", Stream.TRUTH, truth.to_msgpack(), stamp, stamp)
        if seq % 7:  # some frames never got a fused state: they are left out, not guessed
            state = _state(seq, T_est[seq, :3, 3], T_est[seq, :3, :3])
            writer.write("bronchovo/x/state", Stream.STATE, state.to_msgpack(), stamp, stamp)
    writer.close()
    assert cli(["eval", "--mcap", str(path), "--json", str(tmp_path / "s.json")]) == 0
    scores = json.loads((tmp_path / "s.json").read_text())
    expected = sum(1 for s in range(len(T_ref)) if s % 7)
    assert scores["poses"] == {"associated": expected, "estimate": expected, "reference": len(T_ref)}
    est = {s: (s * 0.1, T_est[s]) for s in range(len(T_ref)) if s % 7}
    ref = {s: (s * 0.1, T_ref[s]) for s in range(len(T_ref))}
    assert scores["ate_mm"]["rmse"] == score(associate_by_seq(est, ref))["ate_mm"]["rmse"]
    assert cli(["eval", "--mcap", str(path), "--estimate", "vo"]) == 1  # no vo stream in it
