"""The live views of a running pipeline (``bronchovo up`` on ``sim:SEED``, with a token):

- the live page in a real browser (headless Chromium, driven by Playwright): refused without the
  token, a frame drawn within 2 s, the counter and the status moving, the trajectory in the 3D view,
  no console errors, and a screenshot kept as an artefact (``$BRONCHOVO_ARTEFACTS``, default
  ``test-artefacts/`` in the repository). Skipped, with the reason, where Chromium or Playwright is
  missing (``.ci/run`` installs both);
- Foxglove live (``--foxglove-port``): the recordings' channels advertised, and a subscription's
  messages decode with the advertised schema."""

import asyncio
import base64
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from evaluation.browser import launch, playwright_missing
from shared.processes import free_ports
from tests.helpers import REPO, service_env, wait_until

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """``bronchovo up --source sim:3`` at 10 fps with a token and Foxglove live; (base URL, token,
    Foxglove port) once a pose is served."""
    logs = tmp_path_factory.mktemp("live-logs")
    token = secrets.token_hex(16)
    port, foxglove_port = free_ports(2)
    env = service_env() | {"BRONCHOVO_API_TOKEN": token}
    up = subprocess.Popen(
        [
            sys.executable, "-m", "bronchovo.cli", "up", "--source", "sim:3", "--sim-duration", "60",
            "--rate", "10", "--http-port", str(port), "--foxglove-port", str(foxglove_port),
            "--airway", "sim", "--scope", f"live{time.time_ns()}",
            "--log-dir", str(logs),
        ],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"

    def serving() -> bool:
        try:
            return httpx.get(f"{base}/pose", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        assert wait_until(serving, 90), f"no pose within 90 s; logs in {logs}"
        yield base, token, foxglove_port
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()


def _artefacts() -> Path:
    folder = Path(os.environ.get("BRONCHOVO_ARTEFACTS") or REPO / "test-artefacts")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.mark.skipif(playwright_missing() is not None, reason=str(playwright_missing()))
def test_the_live_page_draws_frames_status_and_trajectory_in_a_real_browser(pipeline):
    from playwright.sync_api import sync_playwright

    base, token, _foxglove_port = pipeline
    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 800})
            errors: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
            assert page.request.get(f"{base}/live").status == 401
            assert page.goto(f"{base}/live?token={token}").status == 200
            assert "token=" not in page.url  # taken off the address bar once read
            started = time.monotonic()
            page.wait_for_function("window.bronchovoLive && window.bronchovoLive.shown > 0", timeout=2000)
            first_frame_s = time.monotonic() - started
            first_seq = page.evaluate("window.bronchovoLive.lastSeq")
            page.wait_for_function(f"window.bronchovoLive.lastSeq > {first_seq} + 5", timeout=5000)
            assert page.text_content("#frame-seq") != "-"
            status = "document.querySelector('#status').textContent"
            page.wait_for_function(f"['ok', 'degraded'].includes({status})")
            page.wait_for_function("window.bronchovoLive.trajectoryPoints > 5", timeout=5000)
            assert page.evaluate("window.bronchovoLive.airwayBranches") > 10  # the map, in 3D
            page.wait_for_function("document.querySelector('#branch').textContent.includes('%')")
            page.wait_for_function("document.querySelector('#services').textContent.includes('vo')")
            page.screenshot(path=str(_artefacts() / "live_page.png"))
            assert not errors, errors
            assert first_frame_s < 2.0
        finally:
            browser.close()


def test_foxglove_live_advertises_the_recordings_channels_and_a_subscription_decodes(pipeline):
    import websockets
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    _base, _token, foxglove_port = pipeline

    async def scenario():
        async with websockets.connect(
            f"ws://127.0.0.1:{foxglove_port}", subprotocols=["foxglove.sdk.v1"]
        ) as ws:
            channels = {}
            while {"/foxglove/camera", "/foxglove/lumens", "/foxglove/pose/fused"} - set(channels):
                message = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if message["op"] == "advertise":
                    channels |= {c["topic"]: c for c in message["channels"]}
            fused = channels["/foxglove/pose/fused"]
            await ws.send(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": fused["id"]}]})
            )
            while not isinstance(message := await asyncio.wait_for(ws.recv(), 10), bytes) or message[0] != 1:
                pass
            data = base64.b64decode(fused["schema"])
            schema = Schema(id=1, name=fused["schemaName"], encoding="protobuf", data=data)
            pose = DecoderFactory().decoder_for("protobuf", schema)(message[13:])
            assert pose.frame_id == "world" and abs(pose.pose.orientation.w) <= 1.0

    asyncio.run(scenario())
