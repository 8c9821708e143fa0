"""The real processes: `bronchovo up`, the source and the recorder, over Zenoh on loopback."""

import json
import re
import signal
import subprocess
import sys
import time

import cv2
import msgpack
import numpy as np
import pytest

from evaluation.loopback import open_session
from shared.bus import ZenohBus
from shared.errors import EXIT_CONFIG
from shared.keys import KeySpace
from shared.messages import SCHEMA_VERSION, Frame, FrameEncoding, Stream, TruthPose
from shared.processes import free_ports
from shared.recording import iter_recorded
from tests.helpers import (
    REPO,
    example,
    run_cli,
    service_env,
    start_service,
    wait_alive,
    wait_until,
    write_image_folder,
)

pytestmark = pytest.mark.e2e
N_IMAGES = 12


def _up(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return run_cli("up", *args, timeout=timeout)


def _frames(path) -> list[Frame]:
    return [Frame.from_msgpack(p) for _k, s, p, _l, _pub in iter_recorded(path) if s is Stream.FRAME]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("images")
    paths = write_image_folder(folder, N_IMAGES, jpeg_every=4)
    out = folder / "run.mcap"
    result = _up(
        "--source", f"images:{folder}", "--only", "source,recorder", "--record", str(out), "--rate", "30"
    )
    assert result.returncode == 0, result.stderr
    return paths, out


def test_image_folder_is_recorded_exactly_in_order(recorded):
    paths, out = recorded
    frames = _frames(out)
    assert [f.seq for f in frames] == list(range(N_IMAGES))
    for path, frame in zip(paths, frames, strict=True):
        if path.suffix == ".jpg":  # JPEG files travel as their own bytes
            assert frame.encoding is FrameEncoding.JPEG and frame.data == path.read_bytes()
        else:
            assert frame.encoding is FrameEncoding.BGR8 and frame.data == cv2.imread(str(path)).tobytes()


def test_replaying_the_recording_through_a_second_recorder_gives_the_same_frames(recorded, tmp_path):
    _paths, first = recorded
    second = tmp_path / "replay.mcap"
    result = _up(
        "--source", f"mcap:{first}", "--only", "source,recorder", "--record", str(second), "--rate", "max"
    )
    assert result.returncode == 0, result.stderr
    assert [f.to_msgpack() for f in _frames(second)] == [f.to_msgpack() for f in _frames(first)]


def test_record_info_reads_the_recording(recorded):
    _paths, out = recorded
    result = run_cli("record", "info", str(out), "--json", timeout=60)
    info = json.loads(result.stdout)
    assert info["channels"]["bronchovo/default/frame"]["count"] == N_IMAGES
    assert info["channels"]["bronchovo/default/frame"]["rate_hz"] == pytest.approx(30, rel=0.3)


def test_a_missing_image_folder_stops_up_before_any_service_starts(tmp_path):
    result = _up("--source", f"images:{tmp_path}/missing", timeout=60)
    assert result.returncode == EXIT_CONFIG
    errors = [line for line in result.stderr.splitlines() if "ERROR" in line]
    assert errors == [errors[0]] and f"image folder not found: {tmp_path}/missing" in errors[0]
    assert "started" not in result.stderr  # the launcher never got as far as its children


def test_a_child_stopped_by_a_configuration_error_is_not_restarted_and_ends_the_run(recorded):
    paths, _out = recorded
    # The rate is the source's own flag, checked when it starts, not by the launcher.
    result = _up("--source", f"images:{paths[0].parent}", "--only", "source", "--rate", "fast", timeout=60)
    assert result.returncode == EXIT_CONFIG
    assert "source stopped on a configuration error, not restarted" in result.stderr
    assert "--rate 'fast'" in result.stderr or "--rate fast" in result.stderr, result.stderr
    assert "restarted (pid" not in result.stderr


def test_dry_run_prints_the_commands(tmp_path):
    result = _up("--source", "images:x", "--only", "source,recorder", "--record", "r.mcap", "--dry-run")
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 2
    assert "-m services.source" in lines[0] and "--wait-for recorder" in lines[0]
    assert "-m services.recorder" in lines[1] and "--out r.mcap" in lines[1]


def test_up_loops_and_vo_backend_reach_the_vo_service_only():
    result = _up("--source", "images:x", "--only", "source,vo", "--vo-backend", "orb", "--loops", "--dry-run")
    source, vo = result.stdout.strip().splitlines()
    assert "-m services.vo" in vo and "--backend orb" in vo and vo.rstrip().endswith("--loops")
    assert "--loops" not in source


@pytest.fixture()
def live_pair(tmp_path):
    """A looping source and a recorder as real processes, plus a test session joined to both."""
    folder = tmp_path / "images"
    write_image_folder(folder, 4)
    scope = f"live{time.time_ns()}"
    p_source, p_recorder, p_test = (f"tcp/127.0.0.1:{p}" for p in free_ports(3))
    common = ["--scope", scope]
    source = start_service(
        "source",
        *common,
        "--listen",
        p_source,
        "--connect",
        p_recorder,
        "--source",
        f"images:{folder}",
        "--loop",
        "--rate",
        "20",
        log_path=tmp_path / "source.log",
    )
    recorder = start_service(
        "recorder",
        *common,
        "--listen",
        p_recorder,
        "--connect",
        p_source,
        "--out",
        str(tmp_path / "live.mcap"),
        log_path=tmp_path / "recorder.log",
    )
    with open_session(listen=[p_test], connect=[p_source, p_recorder]) as session:
        bus = ZenohBus(session, KeySpace(scope=scope), "test")
        try:
            wait_alive(bus, ("source", "recorder"))
            yield {
                "source": source,
                "recorder": recorder,
                "bus": bus,
                "session": session,
                "out": tmp_path / "live.mcap",
                "logs": tmp_path,
            }
        finally:
            bus.close()
            for p in (source, recorder):
                if p.poll() is None:
                    p.kill()
                p.wait()


def _stats(session, keys: KeySpace, service: str) -> dict:
    replies = list(session.get(keys.stats(service), timeout=5.0))
    return json.loads(replies[0].ok.payload.to_bytes())


def _recorded_frames(session, keys: KeySpace) -> dict:
    """The recorder's frame counters; empty until its first frame, good or bad, has arrived (a wait
    must not die of that)."""
    return _stats(session, keys, "recorder")["streams"].get("frame", {})


def test_bad_input_is_counted_and_nothing_dies(live_pair):
    bus, session = live_pair["bus"], live_pair["session"]
    wrong_version = example(Frame).to_msgpack()
    raw = msgpack.unpackb(wrong_version)
    raw["schema"] = SCHEMA_VERSION + 7
    for payload in (b"\xc1garbage", b"", msgpack.packb(raw), msgpack.packb({"schema": 1, "type": "Frame"})):
        bus.publish_bytes(Stream.FRAME, payload)
    assert wait_until(lambda: _recorded_frames(session, bus.keys).get("decode_errors") == 4)
    before = _recorded_frames(session, bus.keys)["received"]
    assert wait_until(lambda: _recorded_frames(session, bus.keys)["received"] > before + 3)
    assert live_pair["source"].poll() is None and live_pair["recorder"].poll() is None
    log = (live_pair["logs"] / "recorder.log").read_text()
    assert "frame.schema: version 8" in log


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("service", ["source", "recorder"])
def test_a_signal_stops_a_service_cleanly_within_two_seconds(live_pair, service, signum):
    process = live_pair[service]
    session, keys = live_pair["session"], live_pair["bus"].keys
    # Something recorded first, so the file exists (on a loaded machine the first frames come later).
    assert wait_until(
        lambda: _stats(session, keys, "recorder")["streams"].get("frame", {}).get("received", 0) > 2
    )
    t0 = time.monotonic()
    process.send_signal(signum)
    code = process.wait(timeout=10)
    elapsed = time.monotonic() - t0
    assert code == 0
    assert elapsed < 2.0, f"{service} took {elapsed:.2f} s to stop"
    if service == "recorder":
        frames = _frames(live_pair["out"])
        assert frames and [f.seq for f in frames] == sorted(f.seq for f in frames)


def test_every_flag_is_documented():
    import argparse

    from services.recorder.__main__ import build_parser as recorder_parser
    from services.source.__main__ import build_parser as source_parser

    for parser in (source_parser(), recorder_parser()):
        for action in parser._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"{parser.prog}: {action.option_strings} has no help"


def test_sigkill_loses_at_most_about_a_second_of_recording(tmp_path):
    endpoint_rec, endpoint_test = (f"tcp/127.0.0.1:{p}" for p in free_ports(2))
    scope = f"kill{time.time_ns()}"
    out = tmp_path / "killed.mcap"
    recorder = start_service(
        "recorder",
        "--scope",
        scope,
        "--listen",
        endpoint_rec,
        "--out",
        str(out),
        log_path=tmp_path / "recorder.log",
    )
    try:
        with open_session(listen=[endpoint_test], connect=[endpoint_rec]) as session:
            bus = ZenohBus(session, KeySpace(scope=scope), "test")
            wait_alive(bus, ("recorder",))
            truth = example(TruthPose)
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                bus.publish(Stream.TRUTH, truth)
                time.sleep(0.01)
            killed_ns = time.time_ns()
            recorder.send_signal(signal.SIGKILL)
            recorder.wait(10)
            bus.close()
    finally:
        if recorder.poll() is None:
            recorder.kill()
    rows = list(iter_recorded(out))
    assert len(rows) > 100
    lost_s = (killed_ns - rows[-1][3]) / 1e9
    assert lost_s < 1.2, f"the last recorded message is {lost_s:.2f} s older than the kill"


def test_ctrl_c_on_the_launcher_stops_every_child_cleanly(tmp_path):
    folder = tmp_path / "images"
    write_image_folder(folder, 20)  # 10 s at 2 fps: still running when Ctrl-C comes
    out = tmp_path / "up.mcap"
    launcher = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bronchovo.cli",
            "up",
            "--source",
            f"images:{folder}",
            "--record",
            str(out),
            "--scope",
            f"up{time.time_ns()}",
            "--log-dir",
            str(tmp_path / "logs"),
            "--rate",
            "2",
        ],
        cwd=REPO,
        env=service_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert wait_until(
        lambda: (
            (tmp_path / "logs" / "recorder.log").exists()
            and "recording to" in (tmp_path / "logs" / "recorder.log").read_text()
        ),
        20,
    )
    launcher.send_signal(signal.SIGINT)
    output, _ = launcher.communicate(timeout=20)
    assert launcher.returncode == 0, output
    assert "source finished" not in output  # it was stopped, not done
    for name in ("source", "recorder"):
        assert "Traceback" not in (tmp_path / "logs" / f"{name}.log").read_text()


def test_the_live_sim_source_streams_the_same_truth_as_sim_sequence(tmp_path):
    from shared.messages import TruthPose
    from shared.trajectory import read_tum

    out = tmp_path / "sim.mcap"
    result = _up(
        "--source",
        "sim:4",
        "--only",
        "source,recorder",
        "--record",
        str(out),
        "--rate",
        "max",
        "--sim-duration",
        "3",
        timeout=180,
    )
    assert result.returncode == 0, result.stderr
    rows = list(iter_recorded(out))
    frames = [Frame.from_msgpack(p) for _k, s, p, _l, _pub in rows if s is Stream.FRAME]
    truths = [TruthPose.from_msgpack(p) for _k, s, p, _l, _pub in rows if s is Stream.TRUTH]
    assert [f.seq for f in frames] == list(range(30)) and [t.seq for t in truths] == list(range(30))
    assert all(f.stamp_ns == t.stamp_ns for f, t in zip(frames, truths, strict=True))
    seq_dir = tmp_path / "seq"
    cli = run_cli("sim", "sequence", "--seed", "4", "--duration", "3", "--out", str(seq_dir), timeout=180)
    assert cli.returncode == 0, cli.stderr
    reference = read_tum(seq_dir / "groundtruth.tum")
    streamed = np.stack([t.T_world_cam for t in truths])
    assert np.allclose(streamed, reference.T_world_cam, atol=1e-5)
    first = cv2.imread(str(seq_dir / "frames" / "000000.png"))
    assert np.array_equal(frames[0].image(), first)
    assert np.allclose(frames[0].K, json_K(seq_dir))


def json_K(seq_dir):
    from shared.camera import Intrinsics

    return Intrinsics.load(seq_dir / "intrinsics.json").K


def answers_have_map(out) -> bool:
    import json

    pose = json.loads((out / "rest_answers.json").read_text())["pose"]
    return pose["map"] is not None and pose["map"]["label"] != ""


def test_the_demo_runs_with_no_setup(tmp_path):
    import json

    result = run_cli("demo", "--out", str(tmp_path), "--duration", "8", timeout=300)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "bronchovo/demo/frame" in out and "the observer fused" in out
    for stream in ("lumens", "depth", "heading", "vo", "looming", "state", "truth"):
        assert f"bronchovo/demo/{stream}" in out
    assert "VO alone:" in out and "fused (ours):" in out and "ATE rmse" in out
    # The simulated airway's map: the tip localised in it, scored with no alignment.
    assert re.search(r"map-aided, in the map frame with no alignment: ATE mean \d+\.\d mm", out), out
    assert (tmp_path / "airway.json").is_file() and answers_have_map(tmp_path)
    assert (tmp_path / "demo_sheet.png").stat().st_size > 10_000
    # The REST answers it saw while running: a live pose, every service alive.
    answers = json.loads((tmp_path / "rest_answers.json").read_text())
    assert answers["pose_status_code"] == 200 and answers["pose"]["status"] in ("ok", "degraded")
    alive = {name for name, entry in answers["health"]["services"].items() if entry["alive"]}
    assert {"source", "detector", "depth", "vo", "observer", "recorder"} <= alive
    scores = json.loads((tmp_path / "scores.json").read_text())
    assert scores["state"]["poses"]["associated"] >= 70 and scores["vo"]["ate_mm"]["rmse"] > 0
    assert (tmp_path / "state.tum").read_text().count("\n") >= 70
