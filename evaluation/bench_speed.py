"""``bronchovo bench speed``: the live pipeline on this machine, every service its own process over Zenoh.

A sweep of frame rates (:func:`main`), each run and measured by :func:`measure`; why the source
replays pre-rendered frames: docs/decisions.md, "bench speed replays pre-rendered frames".
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from shared import launcher
from shared.api_token import auth_headers
from shared.messages import Stream
from shared.processes import free_ports
from shared.recording import iter_recorded

SEED = 300  # an evaluation seed
STAGES = (Stream.LUMENS, Stream.DEPTH, Stream.HEADING, Stream.VO, Stream.LOOMING, Stream.STATE)
HOLD_FRACTION = 0.95


class ProcessSampler:
    """CPU (cores, averaged over the run) and peak RSS of each child, sampled in a thread."""

    def __init__(self, interval_s: float = 0.5) -> None:
        self.interval_s = interval_s
        self.pids: dict[str, int] = {}
        self.peak_rss_mb: dict[str, float] = {}
        self._first: dict[str, tuple[float, float]] = {}
        self._last: dict[str, tuple[float, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self._thread.start()

    def _run(self) -> None:
        import psutil

        procs = {}
        for name, pid in self.pids.items():
            try:
                procs[name] = psutil.Process(pid)
            except psutil.NoSuchProcess:
                continue
        while not self._stop.is_set():
            for name, p in procs.items():
                try:
                    times = p.cpu_times()
                    sample = (time.monotonic(), times.user + times.system)
                    self._first.setdefault(name, sample)
                    self._last[name] = sample
                    rss = p.memory_info().rss / 2**20
                    self.peak_rss_mb[name] = max(rss, self.peak_rss_mb.get(name, 0.0))
                except psutil.NoSuchProcess:
                    continue
            self._stop.wait(self.interval_s)

    def stop(self) -> dict[str, dict[str, float]]:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        out = {}
        for name in self._first:
            (t0, c0), (t1, c1) = self._first[name], self._last[name]
            out[name] = {
                "cpu_cores": (c1 - c0) / (t1 - t0) if t1 > t0 else 0.0,
                "peak_rss_mb": self.peak_rss_mb.get(name, 0.0),
            }
        return out


def poll_health(port: int, stop: threading.Event, latest: dict) -> None:
    import httpx

    while not stop.wait(1.0):
        try:
            latest.update(
                httpx.get(f"http://127.0.0.1:{port}/health", timeout=2.0, headers=auth_headers()).json()
            )
        except (httpx.HTTPError, ValueError):
            continue


def _rate(stamps_ns: list[int]) -> float:
    if len(stamps_ns) < 2:
        return 0.0
    return (len(stamps_ns) - 1) / ((max(stamps_ns) - min(stamps_ns)) / 1e9)


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "n": len(values)}


def prerender(seed: int, duration_s: float, fps: float, size: str, work_dir: Path) -> Path:
    """A fly-through rendered once to PNG files, so the source costs a file read, as a camera would."""
    from shared.camera import parse_size
    from sim.outputs import write_sequence
    from sim.simulation import SimConfig

    width, height = parse_size(size)
    config = SimConfig(seed=seed, duration_s=duration_s, fps=fps, width=width, height=height)
    return write_sequence(config, work_dir / "prerendered", progress=False)


def source_command(
    rate_fps: float, duration_s: float, size: str, seed: int, folder: Path | None, ray_stride: int = 1
) -> tuple[str, tuple[str, ...]]:
    """The source's ``--source`` and its own flags: the pre-rendered frames in ``folder``, or, with
    no folder, the simulator rendering live at ``ray_stride``."""
    if folder is None:
        live = ("--sim-duration", f"{duration_s:g}", "--sim-size", size, "--sim-ray-stride", str(ray_stride))
        return f"sim:{seed}", live
    frames = str(int(duration_s * rate_fps))
    replay = ("--intrinsics", str(folder / "intrinsics.json"), "--max-frames", frames)
    return f"images:{folder / 'frames'}", replay


def measure(
    rate_fps: float,
    duration_s: float,
    size: str,
    seed: int,
    work_dir: Path,
    folder: Path | None,
    ray_stride: int = 1,
) -> dict:
    """One rate: the live pipeline run for ``duration_s`` and what it sustained.

    The source replays simulator frames rendered once beforehand (``folder``, so it costs what
    reading a camera would), or, with no folder, renders them live in the source process, casting
    one ray per ``ray_stride`` x ``ray_stride`` pixels (the source's ``--sim-ray-stride``). It
    measures the sustained fused-state rate; the latency from the frame's capture stamp to each
    stage's output as the recorder received it (lumens, depth, heading, vo, looming, and state,
    which is end to end); each process's CPU (cores, averaged) and peak memory; and the messages
    each service dropped or could not decode (from the observer's ``/health``, which gathers every
    service's counters).
    """
    recording = work_dir / f"speed_{rate_fps:g}.mcap"
    http_port = free_ports(1)[0]
    source, source_args = source_command(rate_fps, duration_s, size, seed, folder, ray_stride)
    commands = launcher.plan(
        source,
        None,
        str(recording),
        scope=f"speed{time.time_ns()}",
        source_args=("--rate", f"{rate_fps:g}", *source_args),
        service_args={"observer": ("--http-port", str(http_port), "--gains", "drift")},
    )
    sampler = ProcessSampler()
    health: dict = {}
    stop_polling = threading.Event()
    poller = threading.Thread(target=poll_health, args=(http_port, stop_polling, health), daemon=True)
    poller.start()
    code = launcher.run(commands, None, str(work_dir / f"logs_{rate_fps:g}"), started=sampler.start)
    stop_polling.set()
    processes = sampler.stop()

    latency: dict[str, list[float]] = {s.value: [] for s in STAGES}
    state_stamps, frame_stamps = [], []
    for _key, stream, _payload, log_ns, publish_ns in iter_recorded(recording):
        if stream in STAGES:
            latency[stream.value].append((log_ns - publish_ns) / 1e6)
        if stream is Stream.STATE:
            state_stamps.append(publish_ns)
        elif stream is Stream.FRAME:
            frame_stamps.append(publish_ns)
    fps, source_fps = _rate(state_stamps), _rate(frame_stamps)
    dropped = {
        name: {
            stream: {"dropped": c.get("dropped", 0), "decode_errors": c.get("decode_errors", 0)}
            for stream, c in (entry.get("stats") or {}).get("streams", {}).items()
            if c.get("received", 0) or c.get("dropped", 0)
        }
        for name, entry in health.get("services", {}).items()
    }
    return {
        "rate_fps": rate_fps,
        "exit_code": code,
        "frames": len(frame_stamps),
        "states": len(state_stamps),
        "source_fps": source_fps,
        "fused_fps": fps,
        "latency_ms": {stream: _percentiles(v) for stream, v in latency.items()},
        "processes": processes,
        "dropped": dropped,
        "health_snapshot_complete": bool(health),
    }


def main(
    rates: list[float],
    duration_s: float,
    size: str,
    p95_target_ms: float,
    live_sim: bool,
    json_path: str | None,
    ray_stride: int = 1,
) -> int:
    """The sweep: :func:`measure` at each rate, stopping at the first rate that does not hold.

    The source replays simulator frames rendered once beforehand (so it costs what
    reading a camera would); ``--live-sim`` renders them live in the source
    process instead, which costs about a core here. A rate
    holds when the fused state keeps at least 95 % of it with p95 within the
    target; the sweep stops at the first rate that does not.
    """
    results = []
    with tempfile.TemporaryDirectory(prefix="bronchovo-speed-") as tmp:
        folder = None if live_sim else prerender(SEED, duration_s, max(rates), size, Path(tmp))
        if live_sim:
            render = "exact" if ray_stride == 1 else f"one ray per {ray_stride}x{ray_stride} pixels"
            print(f"source: the simulator rendering live, {render} (it costs the source process a core)")
        else:
            print(f"source: {int(duration_s * max(rates))} pre-rendered simulator frames read from disk")
        for rate in rates:
            r = measure(rate, duration_s, size, SEED, Path(tmp), folder, ray_stride)
            e2e = r["latency_ms"]["state"]
            r["holds"] = r["fused_fps"] >= HOLD_FRACTION * rate and e2e.get("p95", np.inf) <= p95_target_ms
            results.append(r)
            print(
                f"\n{rate:g} fps at {size}: source {r['source_fps']:.1f} fps, fused {r['fused_fps']:.1f} fps "
                f"({r['states']} states of {r['frames']} frames); end to end "
                f"p50 {e2e.get('p50', np.nan):.0f} / p95 {e2e.get('p95', np.nan):.0f} / "
                f"p99 {e2e.get('p99', np.nan):.0f} ms -> "
                f"{'holds' if r['holds'] else 'does not hold'} (target p95 <= {p95_target_ms:g} ms)"
            )
            print(
                "  stage latency from capture, p50 / p95 ms: "
                + ", ".join(
                    f"{k} {v.get('p50', np.nan):.0f}/{v.get('p95', np.nan):.0f}"
                    for k, v in r["latency_ms"].items()
                )
            )
            print(
                "  processes (cores, peak MB): "
                + ", ".join(
                    f"{k} {v['cpu_cores']:.2f}/{v['peak_rss_mb']:.0f}" for k, v in r["processes"].items()
                )
            )
            drops = {
                f"{svc}.{stream}": c["dropped"]
                for svc, streams in r["dropped"].items()
                for stream, c in streams.items()
                if c["dropped"] or c["decode_errors"]
            }
            print(f"  dropped: {drops or 'none'}")
            if not r["holds"]:
                break
    held = [r["rate_fps"] for r in results if r["holds"]]
    print(f"\nhighest rate that holds: {max(held):g} fps" if held else "\nno rate held")
    if json_path:
        Path(json_path).write_text(json.dumps(results, indent=1))
    return 0
