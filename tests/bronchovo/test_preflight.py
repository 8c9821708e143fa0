"""``bronchovo up`` refuses a configuration it can see is wrong, in one line, before starting anything."""

import socket
import time

import pytest

from bronchovo.preflight import check_port_free, check_up
from shared.errors import EXIT_CONFIG, ConfigError
from tests.helpers import run_cli


@pytest.mark.parametrize(
    ("spec", "says"),
    [
        ("images:/nonexistent", "image folder not found: /nonexistent"),
        ("video:/no/such.mp4", "video file not found: /no/such.mp4"),
        ("mcap:/no/such.mcap", "recording not found: /no/such.mcap"),
        ("sim:seven", "seed must be an integer"),
        ("camera:front", "camera index must be an integer"),
        ("webcam:0", "unknown kind 'webcam'"),
        ("images", "expected sim:SEED"),
    ],
)
def test_a_bad_source_spec_is_named_before_anything_starts(spec, says):
    with pytest.raises(ConfigError, match=says):
        check_up(["source", "observer"], spec)


def test_an_empty_image_folder_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=f"no images .* in {tmp_path}"):
        check_up(["source"], f"images:{tmp_path}")


def test_a_busy_port_is_refused_with_the_flag_that_chose_it():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"--http-port\): 127.0.0.1:{port} cannot be used"):
            check_up(["observer"], None, http_port=port)
        with pytest.raises(ConfigError, match="--port-base"):
            check_up(["vo"], None, ports=[port])
    check_port_free("127.0.0.1", port, "freed")  # and a free one passes


def test_missing_weights_and_a_missing_recording_folder_are_named(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOVO_MODELS", str(tmp_path))
    with pytest.raises(ConfigError, match=f"detector weights not found: {tmp_path}/lumen_yolov8n_int8.onnx"):
        check_up(["detector"], None)
    with pytest.raises(ConfigError, match="the recording's folder not found: /no/where"):
        check_up(["recorder"], None, folders={"the recording's folder": "/no/where"})


def test_up_with_a_bad_source_exits_with_the_config_status_in_about_a_second():
    started = time.monotonic()
    done = run_cli("up", "--source", "images:/nonexistent", "--duration", "30", timeout=60)
    assert done.returncode == EXIT_CONFIG
    errors = [line for line in done.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "image folder not found: /nonexistent" in errors[0], done.stderr
    assert "Traceback" not in done.stderr
    # Interpreter start and imports included; nothing was started, so nothing is waited for.
    assert time.monotonic() - started < 20


def test_a_map_that_does_not_load_is_refused_before_the_observer_starts(tmp_path):
    bad = tmp_path / "airway.json"
    bad.write_text('{"schema": "bronchovo.airway/1", "branches": []}')
    with pytest.raises(ConfigError, match=str(bad)):
        check_up(["observer"], None, airway=str(bad))
    with pytest.raises(ConfigError, match="not found"):
        check_up(["observer"], None, airway=str(tmp_path / "none.json"))


def test_up_maps_a_simulated_airway_only_for_a_simulated_source(tmp_path):
    done = run_cli("up", "--source", "images:/x", "--airway", "sim", "--dry-run", timeout=60)
    assert done.returncode == EXIT_CONFIG and "--airway sim needs a --source sim:SEED" in done.stderr
    done = run_cli(
        "up", "--source", "sim:3", "--airway", "sim", "--dry-run", "--log-dir", str(tmp_path), timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert f"--airway {tmp_path}/airway.json" in done.stdout
    assert (tmp_path / "airway.json").is_file()
