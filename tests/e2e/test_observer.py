"""The observer as a real process: Zenoh in, fused state out, REST and a Zenoh queryable on the side."""

import signal
import time

import httpx
import numpy as np
import pytest

from evaluation.loopback import open_session
from shared.bus import ZenohBus
from shared.errors import EXIT_CONFIG
from shared.keys import KeySpace
from shared.messages import FusedState, Stream
from shared.processes import free_ports
from tests.helpers import heading_input, looming_input, start_service, vo_input, wait_alive, wait_until

pytestmark = pytest.mark.e2e


def test_observer_fuses_serves_rest_and_answers_zenoh_queries(tmp_path):
    scope = f"obs{time.time_ns()}"
    p_obs, p_test = (f"tcp/127.0.0.1:{p}" for p in free_ports(2))
    http_port = free_ports(1)[0]
    observer = start_service(
        "observer",
        "--scope",
        scope,
        "--listen",
        p_obs,
        "--http-port",
        str(http_port),
        log_path=tmp_path / "observer.log",
    )
    base = f"http://127.0.0.1:{http_port}"
    try:
        with open_session(listen=[p_test], connect=[p_obs]) as session, httpx.Client(base_url=base) as http:
            bus = ZenohBus(session, KeySpace(scope=scope), "test")
            states = bus.subscribe(Stream.STATE)
            wait_alive(bus, ("observer",))
            assert wait_until(lambda: _get(http, "/pose") is not None)
            assert http.get("/pose").status_code == 503
            (reply,) = session.get(bus.keys.latest(Stream.STATE), timeout=2.0)
            assert reply.ok is None  # no state yet: an error reply, not made-up data

            # A malformed message is counted and dropped; the service stays up.
            bus.publish_bytes(Stream.VO, b"not msgpack")
            start_ns = time.time_ns() - 3_000_000_000  # 20 frames at 10 fps, all in the past
            for seq in range(20):
                for message in (
                    vo_input(seq, p=(seq * 0.5, 0.0, 0.0)),
                    heading_input(seq),
                    looming_input(seq, speed=5.0),
                ):
                    bus.publish(message.STREAM, _restamped(message, start_ns))
            assert wait_until(lambda: len(states) == 20)

            pose = http.get("/pose").json()
            assert pose["seq"] == 19 and pose["status"] == "ok"
            assert pose["position_mm"][0] > 2.0  # it moved forward with the VO and the speed cue
            assert 0 <= pose["age_ms"] < 60_000
            trajectory = http.get("/trajectory").json()
            assert [p["seq"] for p in trajectory["poses"]] == list(range(20))
            health = http.get("/health").json()
            assert health["services"]["observer"]["alive"] is True
            assert health["services"]["observer"]["stats"]["streams"]["vo"]["decode_errors"] == 1
            assert health["observer"]["join"]["complete"] == 20
            assert "/pose" in http.get("/openapi.json").json()["paths"]

            (reply,) = session.get(bus.keys.latest(Stream.STATE), timeout=2.0)
            latest = FusedState.from_msgpack(reply.ok.payload.to_bytes())
            assert latest.seq == 19 and np.allclose(latest.p_hat, pose["position_mm"])
            bus.close()
        observer.send_signal(signal.SIGINT)
        assert observer.wait(10) == 0
    finally:
        if observer.poll() is None:
            observer.kill()
            observer.wait(10)


def _restamped(message, start_ns):
    import dataclasses

    return dataclasses.replace(message, stamp_ns=start_ns + message.stamp_ns)


def _get(http, path):
    try:
        return http.get(path)
    except httpx.TransportError:
        return None


def test_a_busy_rest_port_is_one_clear_error(tmp_path):
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        observer = start_service(
            "observer",
            "--listen",
            f"tcp/127.0.0.1:{free_ports(1)[0]}",
            "--http-port",
            str(port),
            log_path=tmp_path / "observer.log",
        )
        assert observer.wait(30) == EXIT_CONFIG
    log = (tmp_path / "observer.log").read_text()
    assert f"127.0.0.1:{port}" in log and "port in use" in log
