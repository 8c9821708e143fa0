"""The live page's feed and routes: the page and its frames keep the token rules, a frame carries its
lumens and vanishing point, and a slow client is sent the newest frame, never a queue of old ones.
Served by real uvicorn on 127.0.0.1, with a real WebSocket client (websockets)."""

import asyncio
import contextlib
import json
import struct

import cv2
import httpx
import numpy as np
import pytest
import websockets

from services.observer.api import TrajectoryLog, create_app
from services.observer.live import LiveFeed, vanishing_point_px
from services.observer.service import RestServer
from shared.messages import Frame, FrameEncoding, LumenTrack, LumenTracks
from shared.processes import free_ports
from tests.helpers import heading_input, vo_input
from tests.services.observer.api_helpers import fake_health

TOKEN = "s3cret-token"
K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 128.0], [0.0, 0.0, 1.0]])


def _frame(seq: int, encoding=FrameEncoding.JPEG) -> Frame:
    image = np.full((256, 256, 3), seq % 256, np.uint8)
    return Frame.from_image(image, seq=seq, stamp_ns=seq * 100_000_000, K=K, encoding=encoding)


def _lumens(seq: int) -> LumenTracks:
    track = LumenTrack(track_id=7, box_xyxy=np.array([10.0, 20.0, 60.0, 80.0]), score=0.9, class_id=0)
    return LumenTracks(seq, seq * 100_000_000, 256, 256, (track,))


def _unpack(packet: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack(">I", packet[:4])
    return json.loads(packet[4 : 4 + n]), packet[4 + n :]


def test_a_packet_holds_the_frames_own_lumens_and_vanishing_point_and_a_jpeg_that_decodes():
    feed = LiveFeed()
    feed.update_frame(_frame(3))
    feed.update_lumens(_lumens(3))
    feed.update_heading(heading_input(3, d_cam=(0.1, 0.0, 1.0)))
    header, jpeg = _unpack(feed.packet(feed.newest()))
    assert header["seq"] == 3 and (header["width"], header["height"]) == (256, 256)
    assert header["lumens"] == [[10.0, 20.0, 60.0, 80.0, 7.0]]
    assert header["vanishing_point_px"] == pytest.approx([128.0 + 200.0 * 0.1, 128.0])
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (256, 256, 3)
    assert feed.counters.encoded == 0  # a JPEG frame is passed on as it came


def test_a_bgr_frame_is_encoded_once_when_first_sent_and_a_heading_behind_the_camera_has_no_point():
    feed = LiveFeed()
    feed.update_frame(_frame(0, FrameEncoding.BGR8))  # never sent: never encoded
    feed.update_frame(_frame(1, FrameEncoding.BGR8))
    assert feed.counters.encoded == 0
    feed.packet(feed.newest())
    header, jpeg = _unpack(feed.packet(feed.newest()))  # a second client: the same JPEG
    assert feed.counters.encoded == 1
    assert header["lumens"] is None and header["vanishing_point_px"] is None
    assert jpeg[:2] == b"\xff\xd8"
    assert vanishing_point_px(heading_input(1, d_cam=(1.0, 0.0, 0.0)), K) is None
    assert vanishing_point_px(heading_input(1, valid=False), K) is None


def test_a_client_waiting_is_woken_by_the_next_frame_and_one_that_is_slow_skips_to_the_newest():
    feed = LiveFeed()

    async def scenario():
        waiting = asyncio.create_task(feed.wait_newer(0, timeout_s=2.0))
        await asyncio.sleep(0.05)
        feed.update_frame(_frame(0))
        first = await waiting
        assert first.seq == 0
        feed.sent(first, 0)
        for seq in range(1, 6):  # five frames while the client is busy
            feed.update_frame(_frame(seq))
        newest = await feed.wait_newer(first.version, timeout_s=1.0)
        assert newest.seq == 5
        feed.sent(newest, first.version)
        assert await feed.wait_newer(newest.version, timeout_s=0.05) is None

    asyncio.run(scenario())
    assert feed.counters.sent == 2 and feed.counters.skipped == 4


@contextlib.contextmanager
def _server(feed: LiveFeed, token: str | None = TOKEN):
    app = create_app(TrajectoryLog(), fake_health, token=token, live=feed)
    with RestServer(app, "127.0.0.1", free_ports(1)[0]) as server:
        yield server.address


def test_the_page_needs_the_token_and_its_code_is_served_from_the_package():
    with _server(LiveFeed()) as address, httpx.Client(base_url=address) as client:
        assert client.get("/live").status_code == 401
        assert client.get("/live", params={"token": "wrong"}).status_code == 401
        page = client.get("/live", params={"token": TOKEN})
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert '<canvas id="video"' in page.text
        assert client.get("/live", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        redirect = client.get("/", params={"token": TOKEN}, follow_redirects=False)
        assert redirect.status_code in (302, 307) and redirect.headers["location"] == f"/live?token={TOKEN}"
        for asset in ("live.js", "live.css", "vendor/three/three.module.js", "vendor/three/LICENSE"):
            assert client.get(f"/live/assets/{asset}").status_code == 200, asset
        assert "/live" in client.get("/openapi.json").json()["paths"]


def test_frames_over_the_websocket_need_the_token_and_come_one_per_request():
    feed = LiveFeed()
    feed.update_frame(_frame(0))
    feed.update_lumens(_lumens(0))

    async def scenario(address: str):
        url = address.replace("http://", "ws://") + "/live/ws"
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(url):
                pass
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(url, subprotocols=["bearer", "wrong"]):
                pass
        async with websockets.connect(url, subprotocols=["bearer", TOKEN]) as ws:
            assert ws.subprotocol == "bearer"
            await ws.send("next")
            header, _jpeg = _unpack(await asyncio.wait_for(ws.recv(), 5))
            assert header["seq"] == 0 and header["lumens"][0][4] == 7.0
            for seq in range(1, 4):
                feed.update_frame(_frame(seq))
                feed.update_lumens(_lumens(seq))
            await ws.send("next")
            header, _jpeg = _unpack(await asyncio.wait_for(ws.recv(), 5))
            assert header["seq"] == 3  # the newest, not the next
            assert header["counters"]["clients"] == 1
        async with websockets.connect(url + "?token=" + TOKEN) as ws:  # a token that is no subprotocol
            await ws.send("next")
            header, _jpeg = _unpack(await asyncio.wait_for(ws.recv(), 5))
            assert header["seq"] == 3

    with _server(feed) as address:
        asyncio.run(scenario(address))
    assert feed.counters.skipped == 2 and feed.counters.clients == 0


def test_the_frame_sent_is_the_newest_with_its_lumens_and_a_bare_one_when_no_detector_runs():
    feed = LiveFeed()
    for seq in range(3):
        feed.update_frame(_frame(seq))
    assert feed.newest().seq == 2  # no lumens at all yet: the newest, bare
    feed.update_lumens(_lumens(1))
    assert feed.newest().seq == 1  # frame 2's lumens are still on their way
    feed.update_lumens(_lumens(2))
    assert feed.newest().seq == 2
    feed.update_heading(heading_input(1))
    assert feed.newest().seq == 1  # the newest with its vanishing point too


def test_the_header_has_the_vo_and_true_positions_and_the_map_is_served_to_the_page():
    from shared.airway_map import AirwayMap
    from sim.tree import TreeParams, generate_tree

    feed = LiveFeed(AirwayMap.from_tree(generate_tree(3, TreeParams(generations=3))))
    feed.update(_frame(0))
    feed.update(vo_input(0))
    header, _jpeg = _unpack(feed.packet(feed.newest()))
    assert header["vo_position_mm"] is not None and header["truth_position_mm"] is None
    lines = feed.airway_lines()
    assert len(lines["branches"]) == len(feed.airway) and len(lines["branches"][0]["points_mm"][0]) == 3
    with _server(feed) as address, httpx.Client(base_url=address) as client:
        assert client.get("/live/airway").status_code == 401
        got = client.get("/live/airway", headers={"Authorization": f"Bearer {TOKEN}"})
        assert got.status_code == 200 and got.json() == lines
    with _server(LiveFeed(), token=None) as address, httpx.Client(base_url=address) as client:
        assert client.get("/live/airway").status_code == 404


def test_a_closed_feed_lets_a_waiting_client_go_at_once():
    feed = LiveFeed()

    async def scenario():
        waiting = asyncio.create_task(feed.wait_newer(0, timeout_s=30.0))
        await asyncio.sleep(0.05)
        feed.close()
        return await asyncio.wait_for(waiting, 1.0)

    assert asyncio.run(scenario()) is None


def test_a_restarted_sources_frame_is_not_drawn_with_the_old_runs_lumens():
    feed = LiveFeed()
    feed.update_frame(_frame(4))
    feed.update_lumens(_lumens(4))
    image = np.zeros((256, 256, 3), np.uint8)
    again = Frame.from_image(image, seq=4, stamp_ns=10**18, K=K, encoding=FrameEncoding.JPEG)  # seq 4 again
    feed.update_frame(again)
    header, _jpeg = _unpack(feed.packet(feed.newest()))
    assert header["stamp_ns"] == 4 * 10**8 and header["lumens"] is not None  # the old frame, with its own
    feed.update_lumens(LumenTracks(4, 10**18, 256, 256, ()))
    header, _jpeg = _unpack(feed.packet(feed.newest()))
    assert header["stamp_ns"] == 10**18 and header["lumens"] == []
