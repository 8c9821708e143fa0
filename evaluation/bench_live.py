"""``bronchovo bench live``: what the live page costs and delivers, on the live pipeline.

Two runs of the same pre-rendered fly-through, without the page and with it; :func:`main` says
what is measured and the targets (:data:`TARGETS`).
"""

from __future__ import annotations

import asyncio
import json
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np

from evaluation.bench_speed import SEED, ProcessSampler, poll_health, prerender
from evaluation.browser import launch, playwright_missing
from services.observer.live import live_url
from shared import launcher
from shared.api_token import api_token, auth_headers
from shared.messages import Stream
from shared.processes import free_ports
from shared.recording import iter_recorded

TARGETS = {"observer_cpu_delta": 0.05, "frames_shown": 0.95, "latency_p95_ms": 150.0}
# Frames beyond the measured window for the run with the page: a browser starts in a second or two
# idle and far later on a loaded machine, and the window opens at its first drawn frame.
PAGE_START_S = 20.0


def _wait_for_pose(port: int, timeout_s: float) -> bool:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            reply = httpx.get(f"http://127.0.0.1:{port}/pose", timeout=1.0, headers=auth_headers())
            if reply.status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False


class LiveClients:
    """A browser on the page, a slow WebSocket client and a ``/health`` poller, each in a thread of
    its own, for the run; with the API token when the environment names one."""

    def __init__(self, port: int, slow_client_ms: float, window_s: float) -> None:
        self.port = port
        self.slow_client_ms = slow_client_ms
        self.window_s = window_s
        self.enough = threading.Event()  # the browser has drawn frames for window_s: the run may end
        self.browser: dict = {}
        self.slow: dict = {"frames": 0}
        self.health: dict = {}
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._browse, daemon=True),
            threading.Thread(target=lambda: asyncio.run(self._slow_client()), daemon=True),
            threading.Thread(target=poll_health, args=(port, self._stop, self.health), daemon=True),
        ]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(30)

    def _browse(self) -> None:
        from playwright.sync_api import sync_playwright

        if not _wait_for_pose(self.port, 60):
            return
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": 1100, "height": 800})
            page.goto(live_url(self.port))
            while not self._stop.wait(0.5):
                stats = page.evaluate("window.bronchovoLive ? {shown: window.bronchovoLive.shown, "
                                      "latencies: window.bronchovoLive.latencies, "
                                      "drawn_at: window.bronchovoLive.drawnAt} : null")  # fmt: skip
                if stats and len(stats["drawn_at"]) > 1:
                    # From the page's own clock, first frame drawn to last: the run's tail, after the
                    # source has stopped, is not counted.
                    span_s = (stats["drawn_at"][-1] - stats["drawn_at"][0]) / 1000
                    drawn_fps = (len(stats["drawn_at"]) - 1) / span_s if span_s > 0 else 0.0
                    self.browser = {"shown": stats["shown"], "latencies_ms": stats["latencies"],
                                    "drawn_fps": drawn_fps, "seconds": span_s}  # fmt: skip
                    if span_s >= self.window_s:
                        self.enough.set()
            browser.close()

    async def _slow_client(self) -> None:
        import websockets

        if not await asyncio.to_thread(_wait_for_pose, self.port, 60):
            return
        token = api_token()
        query = f"?token={quote(token)}" if token else ""
        try:
            async with websockets.connect(f"ws://127.0.0.1:{self.port}/live/ws{query}") as ws:
                while not self._stop.is_set():
                    await ws.send("next")
                    await asyncio.wait_for(ws.recv(), 10)
                    self.slow["frames"] += 1
                    await asyncio.sleep(self.slow_client_ms / 1000)
        except websockets.exceptions.ConnectionClosed:
            pass  # the run ended and the observer let its clients go


def run_once(
    folder: Path, rate: float, duration_s: float, work_dir: Path, page: bool, slow_ms: float
) -> dict:
    """One run of the pipeline; with the page it lasts until the browser has drawn ``duration_s`` of
    frames (from its first one), or the frames run out, whenever the browser came up."""
    port = free_ports(1)[0]
    recording = work_dir / f"live_{'page' if page else 'none'}.mcap"
    observer_args = ("--http-port", str(port)) + (() if page else ("--no-live",))
    commands = launcher.plan(
        f"images:{folder / 'frames'}",
        None,
        str(recording),
        scope=f"live{time.time_ns()}",
        source_args=(
            "--rate",
            f"{rate:g}",
            "--intrinsics",
            str(folder / "intrinsics.json"),
            "--max-frames",
            str(int((duration_s + (PAGE_START_S if page else 0.0)) * rate)),
        ),  # fmt: skip
        service_args={"observer": observer_args},
    )
    sampler = ProcessSampler()
    clients = LiveClients(port, slow_ms, duration_s) if page else None

    def started(pids):
        sampler.start(pids)
        if clients is not None:
            clients.start()

    logs = str(work_dir / f"logs_{'page' if page else 'none'}")
    code = launcher.run(
        commands, None, logs, stop=None if clients is None else clients.enough, started=started
    )
    if clients is not None:
        clients.stop()
    states = [
        publish_ns for _k, stream, _p, _l, publish_ns in iter_recorded(recording) if stream is Stream.STATE
    ]
    span_s = (states[-1] - states[0]) / 1e9 if len(states) > 1 else 0.0
    out = {
        "exit_code": code,
        "observer_cores": sampler.stop().get("observer", {}).get("cpu_cores"),
        "fused_fps": (len(states) - 1) / span_s if span_s else 0.0,
    }
    if clients is not None:
        out["browser"] = clients.browser
        out["slow_client_frames"] = clients.slow["frames"]
        counters = ((clients.health.get("services", {}).get("observer") or {}).get("stats") or {}).get(
            "counters", {}
        )
        out["live_counters"] = counters.get("live")
    return out


def main(rate: float, duration_s: float, slow_client_ms: float, json_path: str | None) -> int:
    """Two runs of the same pre-rendered fly-through at the camera rate, every service its own process:

    1. the observer with ``--no-live``: its CPU without the page;
    2. the observer with the page, one headless Chromium (Playwright) showing it for the whole run,
       and one slow WebSocket client that asks for a frame only every ``--slow-client-ms``.

    It prints the observer's CPU in both (the page's cost, target at most 5 % of a core at 10 fps),
    the frames the browser drew against the camera's (target at least 95 %), the latency from each
    frame's capture stamp to its drawing, measured in the browser (target p95 at most 150 ms), and
    what the slow client did to the pipeline: the frames it skipped, counted in ``/health``, and the
    fused rate, which must not fall.
    """
    missing = playwright_missing()
    if missing:
        print(f"bench live: {missing}")
        return 1
    with tempfile.TemporaryDirectory(prefix="bronchovo-live-") as tmp:
        folder = prerender(SEED, duration_s + PAGE_START_S, rate, "256x256", Path(tmp))
        without = run_once(folder, rate, duration_s, Path(tmp), page=False, slow_ms=slow_client_ms)
        with_page = run_once(folder, rate, duration_s, Path(tmp), page=True, slow_ms=slow_client_ms)
    browser = with_page.get("browser") or {}
    latencies = np.asarray(browser.get("latencies_ms") or [np.nan], dtype=float)
    p50, p95 = (float(v) for v in np.nanpercentile(latencies, [50, 95]))
    drawn_fps = browser.get("drawn_fps", 0.0)
    share = drawn_fps / rate
    delta = (with_page["observer_cores"] or 0.0) - (without["observer_cores"] or 0.0)
    counters = with_page.get("live_counters") or {}
    print(
        f"bench live: {duration_s:g} s of pre-rendered 256x256 frames at {rate:g} fps, "
        "each service its own process"
    )
    print(
        f"  observer CPU: {without['observer_cores']:.3f} cores without the page, "
        f"{with_page['observer_cores']:.3f} with a browser and a slow client: {delta:+.3f} "
        f"(target <= +{TARGETS['observer_cpu_delta']:.2f}: {_met(delta <= TARGETS['observer_cpu_delta'])})"
    )
    print(
        f"  frames drawn in the browser: {drawn_fps:.1f} fps, {share:.0%} of the camera's "
        f"(target >= {TARGETS['frames_shown']:.0%}: {_met(share >= TARGETS['frames_shown'])})"
    )
    print(
        f"  capture to screen, in the browser: p50 {p50:.0f} / p95 {p95:.0f} ms over {len(latencies)} frames "
        f"(target p95 <= {TARGETS['latency_p95_ms']:.0f}: {_met(p95 <= TARGETS['latency_p95_ms'])})"
    )
    print(
        f"  a slow client ({slow_client_ms:g} ms a frame) got {with_page.get('slow_client_frames', 0)} "
        "frames; "
        f"/health counts {counters.get('skipped', 'no')} frames skipped by slow clients; the fused rate "
        f"{with_page['fused_fps']:.1f} fps, against {without['fused_fps']:.1f} without the page"
    )
    if json_path:
        Path(json_path).write_text(json.dumps({"without_page": without, "with_page": with_page}, indent=2))
    return 0 if without["exit_code"] == 0 and with_page["exit_code"] == 0 else 1


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"
