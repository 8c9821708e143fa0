"""The REST API's bearer token: over real HTTP on uvicorn, and how the observer's flags set it up."""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path

import httpx
import pytest

from services.observer.__main__ import TOKEN_ENV, api_token, build_parser, check_exposure, make_run
from services.observer.api import TrajectoryLog
from services.observer.core import ObserverCore
from shared.errors import EXIT_CONFIG, ConfigError
from shared.fake_bus import FakeBus
from shared.processes import free_ports
from tests.helpers import ManualClock, heading_input, looming_input, start_service, vo_input, wait_until
from tests.services.observer.api_helpers import api_client

TOKEN = "c2VjcmV0LXRva2VuLWZvci10ZXN0cw"  # 30 characters of a b64token
ENDPOINTS = ("/pose", "/trajectory", "/health")


def _filled() -> TrajectoryLog:
    trajectory = TrajectoryLog()
    core = ObserverCore(clock=ManualClock())
    for seq in range(3):
        for m in (vo_input(seq, p=(seq * 1.0, 0, 0)), heading_input(seq), looming_input(seq)):
            for s in core.update(m):
                trajectory.append(s)
    return trajectory


def test_with_a_token_every_data_endpoint_needs_it_and_the_schema_stays_open():
    with api_client(_filled(), token=TOKEN) as client:
        for path in ENDPOINTS:
            for headers in (
                {},
                {"Authorization": "Bearer wrong-token-of-some-length"},
                {"Authorization": f"Bearer {TOKEN}x"},
                {"Authorization": f"Basic {TOKEN}"},
                {"Authorization": TOKEN},
            ):
                refused = client.get(path, headers=headers)
                assert refused.status_code == 401, (path, headers)
                assert refused.headers["www-authenticate"] == "Bearer"
                assert refused.json() == {"detail": "missing or wrong bearer token"}
            assert client.get(path, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
            assert client.get(path, headers={"Authorization": f"bearer {TOKEN}"}).status_code == 200
        # A header that is not ASCII is refused, not a server error (the comparison is on bytes).
        raw = httpx.Headers([(b"Authorization", b"Bearer caf\xe9-" + TOKEN.encode())])
        assert client.get("/pose", headers=raw).status_code == 401

        spec = client.get("/openapi.json")
        assert spec.status_code == 200
        body = spec.json()
        assert body["components"]["securitySchemes"]["HTTPBearer"] == {
            "type": "http",
            "scheme": "bearer",
            "description": "the observer's API token (--http-token-file)",
        }
        for path in ENDPOINTS:
            operation = body["paths"][path]["get"]
            assert operation["security"] == [{"HTTPBearer": []}]
            assert "401" in operation["responses"]


def test_without_a_token_the_api_is_open_and_declares_no_scheme():
    with api_client(_filled()) as client:
        for path in ENDPOINTS:
            assert client.get(path).status_code == 200
            assert (
                client.get(path, headers={"Authorization": "Bearer anything-at-all-here"}).status_code == 200
            )
        body = client.get("/openapi.json").json()
        assert "securitySchemes" not in body.get("components", {})
        assert all("security" not in body["paths"][p]["get"] for p in ENDPOINTS)


# --- where the token comes from -------------------------------------------------------------------


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_the_token_comes_from_the_flag_then_the_env_file_then_the_env_value(tmp_path: Path):
    flag, env_file = tmp_path / "flag", tmp_path / "env"
    flag.write_text(f"{TOKEN}A\n")  # a trailing newline, as `openssl rand -hex 32 > FILE` writes
    env_file.write_text(f"  {TOKEN}B  ")
    env = {TOKEN_ENV["file"]: str(env_file), TOKEN_ENV["value"]: f"{TOKEN}C"}
    assert api_token(_args("--http-token-file", str(flag)), env) == f"{TOKEN}A"
    assert api_token(_args(), env) == f"{TOKEN}B"
    assert api_token(_args(), {TOKEN_ENV["value"]: f"{TOKEN}C"}) == f"{TOKEN}C"
    assert api_token(_args(), {}) is None
    assert api_token(_args(), {TOKEN_ENV["value"]: ""}) is None


@pytest.mark.parametrize(
    "content, message",
    [
        ("", "at least 16 characters"),
        ("short", "at least 16 characters"),
        ("has spaces in the middle of it", "at least 16 characters"),
        ("caf\u00e9" * 8, "at least 16 characters"),
    ],
)
def test_a_set_but_unusable_token_is_a_config_error(tmp_path: Path, content: str, message: str):
    path = tmp_path / "token"
    path.write_text(content)
    with pytest.raises(ConfigError, match=message):
        api_token(_args("--http-token-file", str(path)), {})
    with pytest.raises(ConfigError, match="no-such-file"):
        api_token(_args("--http-token-file", str(tmp_path / "no-such-file")), {})


def test_a_non_loopback_address_needs_a_token_or_an_explicit_no_auth(caplog):
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        check_exposure(host, None, no_auth=False)
    for host in ("0.0.0.0", "::", "10.0.0.3", "cart.local"):
        check_exposure(host, TOKEN, no_auth=False)
        with pytest.raises(ConfigError, match=f"REST on {host} needs a bearer token: pass --http-token-file"):
            check_exposure(host, None, no_auth=False)
    with caplog.at_level(logging.WARNING):
        check_exposure("0.0.0.0", None, no_auth=True)
    assert [r.levelname for r in caplog.records] == ["WARNING"]
    assert "0.0.0.0 without a token (--http-no-auth)" in caplog.records[0].getMessage()


def test_make_run_refuses_before_anything_starts(monkeypatch):
    for name in TOKEN_ENV.values():
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ConfigError, match="needs a bearer token"):
        make_run(_args("--http-host", "0.0.0.0"))
    make_run(_args("--http-host", "0.0.0.0", "--no-http"))  # nothing to protect
    make_run(_args("--http-host", "0.0.0.0", "--http-no-auth"))


def test_an_open_rest_port_stops_the_observer_in_one_line_before_it_opens_a_session(tmp_path, monkeypatch):
    for name in TOKEN_ENV.values():
        monkeypatch.delenv(name, raising=False)
    log_path = tmp_path / "observer.log"
    observer = start_service(
        "observer",
        "--http-host",
        "0.0.0.0",
        "--http-port",
        str(free_ports(1)[0]),
        "--listen",
        f"tcp/127.0.0.1:{free_ports(1)[0]}",
        log_path=log_path,
    )
    try:
        assert observer.wait(60) == EXIT_CONFIG
    finally:
        if observer.poll() is None:
            observer.kill()
            observer.wait(10)
    # One line, and not the runner's "peer mode, connect ..." that comes before the session opens.
    (line,) = log_path.read_text().splitlines()
    assert "ERROR shared.service: observer: configuration error: REST on 0.0.0.0 needs a bearer token" in line


def test_the_flags_reach_the_served_app(tmp_path: Path, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV["value"], raising=False)
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    port = free_ports(1)[0]
    monkeypatch.setenv(TOKEN_ENV["file"], str(token_file))
    run = make_run(_args("--http-port", str(port)))
    bus, stop = FakeBus("observer"), threading.Event()
    thread = threading.Thread(target=run, args=(bus, stop), daemon=True)
    thread.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
            assert wait_until(lambda: _status(client, "/health", {}) == 401)
            ok = {"Authorization": f"Bearer {TOKEN}"}
            assert client.get("/health", headers=ok).json()["services"]["observer"]["alive"] is True
            assert client.get("/pose", headers=ok).status_code == 503  # nothing fused yet
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive()


def _status(client: httpx.Client, path: str, headers: dict) -> int | None:
    try:
        return client.get(path, headers=headers).status_code
    except httpx.TransportError:
        return None
