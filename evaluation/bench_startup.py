"""``bronchovo bench startup``: from ``bronchovo up`` on the built-in simulator to the first fused pose.

It starts the whole pipeline as ``up`` does (every service its own process, the simulator rendering
live in the source) and watches it from outside, as a user would: the observer's ``/health`` for
when each service is alive and when the source publishes its first frame, and ``GET /pose`` for the
first fused state. Each run is a cold start of every process; what the OS caches between runs
(the libraries' files) is not cleared, so the first run after a boot can take longer.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path

from shared import launcher
from shared.api_token import auth_headers
from shared.processes import free_ports

POLL_S = 0.05


def _frames_published(services: dict) -> int:
    streams = ((services.get("source") or {}).get("stats") or {}).get("streams", {})
    return int((streams.get("frame") or {}).get("published", 0))


def timeline(seed: int, size: str, rate: float, timeout_s: float, work_dir: Path) -> dict:
    """Seconds from the launch to each service's liveliness, the first frame and the first pose."""
    import httpx

    port = free_ports(1)[0]
    commands = launcher.plan(
        f"sim:{seed}",
        None,
        None,
        scope=f"startup{time.time_ns()}",
        source_args=("--rate", f"{rate:g}", "--sim-duration", f"{timeout_s + 10:g}", "--sim-size", size),
        service_args={"observer": ("--http-port", str(port))},
    )
    stop = threading.Event()
    t0 = time.monotonic()
    runner = threading.Thread(
        target=launcher.run, args=(commands, None, str(work_dir / "logs"), stop), daemon=True
    )
    runner.start()
    alive: dict[str, float] = {}
    out: dict = {"alive_s": alive, "first_frame_s": None, "first_pose_s": None}
    base = f"http://127.0.0.1:{port}"
    headers = auth_headers()
    try:
        with httpx.Client(timeout=1.0, headers=headers) as client:
            while time.monotonic() - t0 < timeout_s and runner.is_alive():
                now = time.monotonic() - t0
                try:
                    services = client.get(f"{base}/health").json().get("services", {})
                    for name, entry in services.items():
                        if entry.get("alive"):
                            alive.setdefault(name, now)
                    if out["first_frame_s"] is None and _frames_published(services):
                        out["first_frame_s"] = now
                    if client.get(f"{base}/pose").status_code == 200:
                        out["first_pose_s"] = time.monotonic() - t0
                        break
                except (httpx.HTTPError, ValueError):
                    pass  # the observer's API is not up yet
                time.sleep(POLL_S)
    finally:
        stop.set()
        runner.join(30.0)
    return out


def main(runs: int, seed: int, size: str, rate: float, timeout_s: float, json_path: str | None) -> int:
    results = []
    print(f"bench startup: bronchovo up --source sim:{seed} at {rate:g} fps, {size}, {runs} cold starts")
    for k in range(runs):
        with tempfile.TemporaryDirectory(prefix="bronchovo-startup-") as tmp:
            r = timeline(seed, size, rate, timeout_s, Path(tmp))
        results.append(r)
        alive = ", ".join(f"{name} {s:.1f}" for name, s in sorted(r["alive_s"].items(), key=lambda x: x[1]))
        frame, pose = r["first_frame_s"], r["first_pose_s"]
        print(
            f"run {k + 1}: alive at (s) {alive or 'none seen'}; first frame "
            f"{'-' if frame is None else f'{frame:.1f} s'}; first fused pose "
            f"{f'{pose:.1f} s' if pose is not None else f'none within {timeout_s:g} s'}"
        )
    poses = [r["first_pose_s"] for r in results if r["first_pose_s"] is not None]
    if poses:
        print(f"first fused pose: median {sorted(poses)[len(poses) // 2]:.1f} s, worst {max(poses):.1f} s")
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=1))
    return 0 if len(poses) == len(results) else 1
