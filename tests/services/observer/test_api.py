"""The REST app served by real uvicorn on 127.0.0.1, queried over real HTTP (httpx)."""

import numpy as np

from services.observer.api import TrajectoryLog
from services.observer.core import ObserverCore
from shared.messages import FusedState
from tests.helpers import ManualClock, example, heading_input, looming_input, vo_input
from tests.services.observer.api_helpers import api_client


def test_pose_is_503_before_the_first_state_then_the_latest_with_its_age():
    trajectory = TrajectoryLog()
    with api_client(trajectory, now_ns=250_000_000) as client:
        _pose_and_trajectory(client, trajectory)


def _pose_and_trajectory(client, trajectory):
    assert client.get("/pose").status_code == 503
    core = ObserverCore(clock=ManualClock())
    for seq in range(3):
        for m in (vo_input(seq, p=(seq * 1.0, 0, 0)), heading_input(seq), looming_input(seq)):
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
    clock = ManualClock()
    trajectory = TrajectoryLog(clock=clock)
    core = ObserverCore(clock=ManualClock())
    for m in (vo_input(0), heading_input(0), looming_input(0)):
        for s in core.update(m):
            trajectory.append(s)
    with api_client(trajectory) as client:
        assert client.get("/pose").json()["status"] == "ok"
        clock.now = 1.0
        body = client.get("/pose").json()
        assert body["status"] == "degraded" and body["since_update_ms"] == 1000.0
        clock.now = 3.0
        assert client.get("/pose").json()["status"] == "lost"


def test_health_and_openapi():
    with api_client(TrajectoryLog()) as client:
        _health_and_openapi(client)


def _health_and_openapi(client):
    assert client.get("/health").json()["services"]["vo"]["alive"] is True
    spec = client.get("/openapi.json").json()
    assert {"/pose", "/trajectory", "/health"} <= set(spec["paths"])


def test_with_a_map_the_pose_says_which_airway_the_tip_is_in_and_how_far_the_target_is():
    with_map = example(FusedState)  # the one with a map
    trajectory = TrajectoryLog()
    trajectory.append(with_map)
    with api_client(trajectory, now_ns=with_map.stamp_ns) as client:
        body = client.get("/pose").json()
        schema = client.get("/openapi.json").json()["components"]["schemas"]
    view = body["map"]
    assert (view["label"], view["lobe"], view["generation"], view["branch_id"]) == ("RLL.1", "RLL", 4, 12)
    assert np.allclose(view["position_mm"], with_map.map.T_map_cam[:3, 3])
    assert view["runner_up"] == {"branch_id": 11, "label": "RML", "confidence": 0.2}
    assert view["target_distance_mm"] == 42.0 and view["target_path"] == [12, 5, 2, 6, 30]
    assert "MapView" in schema and "target_path" in schema["MapView"]["properties"]
