import json
import threading

import pytest

from services.recorder.info import recording_info
from services.recorder.service import RecorderConfig, run
from services.recorder.writer import RecordingOptions, RecordingWriter
from shared.errors import ConfigError
from shared.fake_bus import FakeBus
from shared.keys import KeySpace
from shared.messages import Looming, Stream, TruthPose
from shared.recording import RecordingError, iter_recorded
from tests.helpers import every_message, example


def _write(path, messages, options=None, clock=None):
    keys = KeySpace()
    extra = {"clock": clock} if clock else {}
    writer = RecordingWriter(path, {"config": "{}"}, options or RecordingOptions(), **extra)
    for i, m in enumerate(messages):
        writer.write(keys.stream(m.STREAM), m.STREAM, m.to_msgpack(), 1_000 + i, m.stamp_ns)
    return writer


def test_written_messages_read_back_with_times_and_metadata(tmp_path):
    messages = every_message()
    _write(tmp_path / "r.mcap", messages).close()
    rows = list(iter_recorded(tmp_path / "r.mcap"))
    assert [r[2] for r in rows] == [m.to_msgpack() for m in messages]
    assert [r[1] for r in rows] == [m.STREAM for m in messages]
    assert [r[3] for r in rows] == list(range(1000, 1000 + len(messages)))  # log time: receive time
    assert [r[4] for r in rows] == [m.stamp_ns for m in messages]  # publish time: frame stamp
    info = recording_info(tmp_path / "r.mcap")
    assert info["metadata"]["bronchovo"]["config"] == "{}"
    assert info["channels"]["bronchovo/default/frame"]["count"] == 2
    assert not info["truncated"]


def test_a_file_cut_short_reads_up_to_its_last_complete_chunk(tmp_path):
    messages = every_message() * 20
    writer = _write(tmp_path / "r.mcap", messages[:100], RecordingOptions(flush_interval_s=0.0))
    # 100 messages flushed chunk by chunk; then a crash: no summary, a torn tail.
    writer._writer.flush()
    data = (tmp_path / "r.mcap").read_bytes()
    writer._file.close()  # as the kernel would after a SIGKILL: what was written stays
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 37])
    info = recording_info(tmp_path / "cut.mcap")
    assert info["truncated"]
    assert 95 <= info["messages"] < 100


def test_rotation_by_duration(tmp_path):
    now = [0.0]
    writer = _write(tmp_path / "r.mcap", [], RecordingOptions(max_seconds=1.0), clock=lambda: now[0])
    keys = KeySpace()
    truth = example(TruthPose)
    for i in range(7):  # files hold t = 0..1.0, 1.5..2.5 and 3.0
        now[0] = i * 0.5
        writer.write(keys.stream(Stream.TRUTH), Stream.TRUTH, truth.to_msgpack(), i, i)
    writer.close()
    assert [p.name for p in writer.files] == ["r_0000.mcap", "r_0001.mcap", "r_0002.mcap"]
    assert [recording_info(p)["messages"] for p in writer.files] == [3, 3, 1]


def test_not_mcap_and_missing_paths_are_clear_errors(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"hello world, not mcap at all")
    with pytest.raises(RecordingError, match="x.mcap"):
        recording_info(tmp_path / "x.mcap")
    with pytest.raises(ConfigError, match="nope.mcap"):
        recording_info(tmp_path / "nope.mcap")
    with pytest.raises(ConfigError, match="no_dir"):
        RecordingWriter(tmp_path / "no_dir" / "r.mcap", {}, RecordingOptions())


def test_recorder_service_records_valid_and_counts_bad_on_a_fake_bus(tmp_path):
    bus = FakeBus("recorder")
    stop = threading.Event()
    config = RecorderConfig(out=str(tmp_path / "r.mcap"), settings={"a": 1})
    thread = threading.Thread(target=run, args=(bus, config, stop))
    thread.start()
    try:
        assert _wait(lambda: "**" in bus._subscribers)
        truth = example(TruthPose)
        bus.publish(Stream.TRUTH, truth)
        bus.inject(bus.keys.stream(Stream.FRAME), b"garbage")
        bus.publish(Stream.LOOMING, example(Looming))
        assert _wait(lambda: bus.stats.counters("looming").received == 1)
    finally:
        stop.set()
        thread.join(5)
    info = recording_info(tmp_path / "r.mcap")
    assert {t: c["count"] for t, c in info["channels"].items()} == {
        "bronchovo/default/truth": 1,
        "bronchovo/default/looming": 1,
        "/foxglove/pose/truth": 1,  # the truth's Foxglove view (tests/services/recorder/test_foxglove.py)
        "/foxglove/tf": 1,
    }
    assert bus.stats.counters("frame").decode_errors == 1
    assert json.loads(info["metadata"]["bronchovo"]["config"]) == {"a": 1}


def _wait(predicate, timeout=5.0):
    from tests.helpers import wait_until

    return wait_until(predicate, timeout)


def test_an_existing_recording_is_never_overwritten(tmp_path):
    from services.recorder.writer import RecordingOptions, RecordingWriter

    first = tmp_path / "run.mcap"
    first.write_bytes(b"a crashed recorder's file")
    writer = RecordingWriter(first, {}, RecordingOptions())
    writer.write("bronchovo/default/truth", None, b"x", 1, 1)
    writer.close()
    assert first.read_bytes() == b"a crashed recorder's file"
    assert writer.files == [tmp_path / "run.1.mcap"]
