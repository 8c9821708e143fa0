"""The REST app served by real uvicorn on 127.0.0.1, queried over real HTTP (httpx)."""

import contextlib

import httpx
import numpy as np

from services.observer.api import create_app
from services.observer.core import ObserverCore, TrajectoryLog
from services.observer.service import RestServer
from shared.messages import FusedState
from shared.processes import free_ports
from tests.helpers import every_message
from tests.services.observer.test_observer_core import Clock, _heading, _looming, _vo


def fake_health() -> dict:
    return {"observer": {"status": "ok"}, "services": {"vo": {"alive": True, "stats": None}}}


@contextlib.contextmanager
def _client(trajectory, now_ns=0, token=None):
    """A client of the app on real uvicorn; with ``token``, the app requires it."""
    app = create_app(trajectory, fake_health, clock_ns=lambda: now_ns, token=token)
    with (
        RestServer(app, "127.0.0.1", free_ports(1)[0]) as server,
        httpx.Client(base_url=server.address) as client,
    ):
        yield client


def test_pose_is_503_before_the_first_state_then_the_latest_with_its_age():
    trajectory = TrajectoryLog()
    with _client(trajectory, now_ns=250_000_000) as client:
        _pose_and_trajectory(client, trajectory)


def _pose_and_trajectory(client, trajectory):
    assert client.get("/pose").status_code == 503
    core = ObserverCore(clock=Clock())
    for seq in range(3):
        for m in (_vo(seq, p=(seq * 1.0, 0, 0)), _heading(seq), _looming(seq)):
            for s in core.update(m):
                trajectory.append(s)
    body = client.get("/pose").json()
    assert body["seq"] == 2 and body["status"] == "ok"
    assert body["age_ms"] == 50.0  # 250 ms now, frame 2 stamped at 200 ms
    assert np.allclose(body["position_mm"], trajectory.latest().p_hat)
    assert len(body["orientation_quat_xyzw"]) == 4

    everything = client.get("/trajectory").json()
    assert [p["seq"] for p in everything["poses"]] == [0, 1, 2] and everything["total"] == 3
    newer = client.get("/trajectory", params={"since": everything["poses"][0]["stamp_ns"]}).json()
    assert [p["seq"] for p in newer["poses"]] == [1, 2]
    assert client.get("/trajectory", params={"since": -1}).status_code == 422
    # since is an int64 stamp: the largest one is taken (and echoed), anything larger is refused.
    assert client.get("/trajectory", params={"since": 2**63 - 1}).json()["next_since"] == 2**63 - 1
    assert client.get("/trajectory", params={"since": 2**63}).status_code == 422


def test_pose_status_turns_degraded_then_lost_when_the_observer_stops_stepping():
    clock = Clock()
    trajectory = TrajectoryLog(clock=clock)
    core = ObserverCore(clock=Clock())
    for m in (_vo(0), _heading(0), _looming(0)):
        for s in core.update(m):
            trajectory.append(s)
    with _client(trajectory) as client:
        assert client.get("/pose").json()["status"] == "ok"
        clock.now = 1.0
        body = client.get("/pose").json()
        assert body["status"] == "degraded" and body["since_update_ms"] == 1000.0
        clock.now = 3.0
        assert client.get("/pose").json()["status"] == "lost"


def test_health_and_openapi():
    with _client(TrajectoryLog()) as client:
        _health_and_openapi(client)


def _health_and_openapi(client):
    assert client.get("/health").json()["services"]["vo"]["alive"] is True
    spec = client.get("/openapi.json").json()
    assert {"/pose", "/trajectory", "/health"} <= set(spec["paths"])


def test_with_a_map_the_pose_says_which_airway_the_tip_is_in_and_how_far_the_target_is():
    with_map = next(m for m in every_message() if isinstance(m, FusedState) and m.map is not None)
    trajectory = TrajectoryLog()
    trajectory.append(with_map)
    with _client(trajectory, now_ns=with_map.stamp_ns) as client:
        body = client.get("/pose").json()
        schema = client.get("/openapi.json").json()["components"]["schemas"]
    view = body["map"]
    assert (view["label"], view["lobe"], view["generation"], view["branch_id"]) == ("RLL.1", "RLL", 4, 12)
    assert np.allclose(view["position_mm"], with_map.map.T_map_cam[:3, 3])
    assert view["runner_up"] == {"branch_id": 11, "label": "RML", "confidence": 0.2}
    assert view["target_distance_mm"] == 42.0 and view["target_path"] == [12, 5, 2, 6, 30]
    assert "MapView" in schema and "target_path" in schema["MapView"]["properties"]
