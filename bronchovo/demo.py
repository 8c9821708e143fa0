"""``bronchovo demo``: a simulated bronchoscopy through the whole pipeline.

The simulator streams a fly-through over Zenoh; the detector, depth, VO,
observer and recorder services run as their own processes, the observer
serving REST; then the recording is read back: a contact sheet shows what the
pipeline saw, the tracked lumens (green, with their SORT ids) and the
vanishing-point heading (red cross), and a summary says what the observer fused.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from services.observer.live import live_url
from services.recorder.info import format_info, recording_info
from shared import launcher
from shared.messages import Frame, FusedState, Heading, LumenTracks, Stream, TruthPose
from shared.processes import free_ports
from shared.recording import iter_recorded
from sim.outputs import draw_box

DEMO_GAINS = "drift"  # the observer preset for live VO (services/observer/estimator.py)
SHEET_FRAMES = 6


def _draw(frame: Frame, tracks: LumenTracks | None, heading: Heading | None) -> np.ndarray:
    image = frame.image().copy()
    if tracks is not None:
        for t in tracks.tracks:
            draw_box(image, tuple(int(round(v)) for v in t.box_xyxy), str(t.track_id), (60, 230, 60))
    if heading is not None and heading.valid and heading.d_cam[2] > 0.05:
        u, v, w = frame.K @ heading.d_cam
        point = (int(round(u / w)), int(round(v / w)))
        cv2.drawMarker(image, point, (40, 40, 255), cv2.MARKER_CROSS, 14, 2)
    return image


def contact_sheet(recording: Path, out: Path) -> int:
    """The recording's frames with their lumens and heading; returns how many frames it shows."""
    frames: dict[int, Frame] = {}
    tracks: dict[int, LumenTracks] = {}
    headings: dict[int, Heading] = {}
    for _key, stream, payload, _log, _pub in iter_recorded(recording):
        if stream is Stream.FRAME:
            m = Frame.from_msgpack(payload)
            frames[m.seq] = m
        elif stream is Stream.LUMENS:
            m = LumenTracks.from_msgpack(payload)
            tracks[m.seq] = m
        elif stream is Stream.HEADING:
            m = Heading.from_msgpack(payload)
            headings[m.seq] = m
    seqs = sorted(s for s in frames if s in tracks)
    if not seqs:
        return 0
    chosen = [seqs[i] for i in np.linspace(0, len(seqs) - 1, min(SHEET_FRAMES, len(seqs))).astype(int)]
    cv2.imwrite(str(out), np.hstack([_draw(frames[s], tracks.get(s), headings.get(s)) for s in chosen]))
    return len(chosen)


def fused_summary(recording: Path) -> str:
    """How many frames the observer fused, with what status, and where it ended."""
    states = [
        FusedState.from_msgpack(p) for _k, s, p, _l, _pub in iter_recorded(recording) if s is Stream.STATE
    ]
    if not states:
        return "the observer published no fused state (see logs/observer.log)"
    statuses = collections.Counter(s.status.value for s in states)
    last = states[-1]
    counts = ", ".join(f"{k} {v}" for k, v in statuses.items())
    return (
        f"the observer fused {len(states)} frames ({counts}); "
        f"last tip position {np.round(last.p_hat, 1).tolist()} mm, insertion speed {last.v_hat:.1f} mm/s"
    )


class RestWatcher:
    """Polls the observer's REST API while the demo runs: prints progress, keeps the last answers."""

    def __init__(self, port: int, every_s: float = 3.0) -> None:
        self.base = f"http://127.0.0.1:{port}"
        self.every_s = every_s
        self.answers: dict[str, object] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self, _pids=None) -> None:
        self._thread.start()

    def _run(self) -> None:
        import httpx

        from shared.api_token import auth_headers

        started = time.monotonic()
        while not self._stop.wait(self.every_s):
            try:
                pose = httpx.get(f"{self.base}/pose", timeout=2.0, headers=auth_headers())
                health = httpx.get(f"{self.base}/health", timeout=2.0, headers=auth_headers()).json()
            except (httpx.HTTPError, ValueError):
                continue
            if not health["services"].get("source", {}).get("alive"):
                continue  # the run is ending: services are being stopped in order
            self.answers.update({"pose_status_code": pose.status_code, "health": health})
            elapsed = time.monotonic() - started
            if pose.status_code != 200:
                print(f"   {elapsed:5.0f} s: no fused pose yet ({pose.status_code})", flush=True)
                continue
            p = pose.json()
            self.answers["pose"] = p
            alive = sum(1 for entry in health["services"].values() if entry["alive"])
            where = ""
            if p.get("map"):
                m = p["map"]
                where = (
                    f" in {m['label']} ({m['confidence']:.0%}, {m['distance_along_branch_mm']:.0f} mm in),"
                )
            print(
                f"   {elapsed:5.0f} s: frame {p['seq']}, {p['status']},{where} tip at "
                f"{np.round(p['position_mm'], 1).tolist()} mm, {p['speed_mm_s']:.1f} mm/s, "
                f"{p['age_ms']:.0f} ms old; {alive} services alive",
                flush=True,
            )

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(5.0)
        return self.answers


def score_recording(recording: Path, out: Path) -> list[str]:
    """ATE/RPE of the VO alone and of the fused state against the truth; TUM files, plots, JSON."""
    from evaluation.trajectory_eval import (
        associate_by_seq,
        format_scores,
        plot,
        score,
        trajectories_from_mcap,
    )
    from shared.trajectory import Trajectory, write_tum

    lines, scores = [], {}
    truth = None
    for name in ("vo", "state"):
        est, truth = trajectories_from_mcap(recording, name)
        associated = associate_by_seq(est, truth)
        scores[name] = score(associated)
        label = "VO alone" if name == "vo" else "fused (ours)"
        lines.append(format_scores(label, scores[name]))
        plot(out / f"{name}.png", associated, f"{label} against the simulator's truth")
        write_tum(out / f"{name}.tum", Trajectory(associated.t_s, associated.T_est))
    seqs = sorted(truth)
    write_tum(
        out / "truth.tum",
        Trajectory(np.array([truth[s][0] for s in seqs]), np.stack([truth[s][1] for s in seqs])),
    )
    (out / "scores.json").write_text(json.dumps(scores, indent=1))
    return lines


def write_airway(seed: int, out: Path) -> Path:
    """The simulated airway's map, as a CT of it would give (geometry and labels, no trajectory)."""
    from shared.airway_map import AirwayMap
    from sim.simulation import SimConfig
    from sim.tree import generate_tree

    path = out / "airway.json"
    AirwayMap.from_tree(generate_tree(seed, SimConfig().tree)).save(path)
    return path


def score_map(recording: Path, airway_path: Path) -> str:
    """The map-aided estimate against the truth, in the map frame with no alignment (a clinician gets
    none): position error, and how often its branch is the one whose centreline is nearest the true
    tip (the demo's truth stream has no branch labels; `bench navigation` scores the simulator's)."""
    from shared.airway_map import AirwayMap

    maps, truth = {}, {}
    for _key, stream, payload, _log, _pub in iter_recorded(recording):
        if stream is Stream.STATE:
            state = FusedState.from_msgpack(payload)
            if state.map is not None:
                maps[state.seq] = state.map
        elif stream is Stream.TRUTH:
            pose = TruthPose.from_msgpack(payload)
            truth[pose.seq] = pose.T_world_cam[:3, 3]
    seqs = sorted(set(maps) & set(truth))
    if not seqs:
        return "map-aided: no fused state with a map pose had a truth to score against"
    est = np.stack([maps[s].T_map_cam[:3, 3] for s in seqs])
    ref = np.stack([truth[s] for s in seqs])
    error = np.linalg.norm(est - ref, axis=1)
    nearest, _s, _d = AirwayMap.load(airway_path).nearest(ref)
    agree = np.mean([maps[s].branch_id == b for s, b in zip(seqs, nearest, strict=True)])
    last = maps[seqs[-1]]
    return (
        f"map-aided, in the map frame with no alignment: ATE mean {error.mean():.1f} mm, RMSE "
        f"{np.sqrt(np.mean(error**2)):.1f} mm, {np.mean(error < 5):.0%} of frames within 5 mm, "
        f"{np.mean(error < 10):.0%} within 10 mm; branch = nearest centreline to the true tip in "
        f"{agree:.0%} of {len(seqs)} frames; it ended in {last.label} ({last.lobe}, generation "
        f"{last.generation}, {last.confidence:.0%})"
    )


def run_demo(out: Path, seed: int, duration_s: float, stop: threading.Event) -> int:
    out.mkdir(parents=True, exist_ok=True)
    print("bronchovo demo: a simulated bronchoscopy through the whole pipeline")
    recording = out / "demo.mcap"
    # An earlier demo's recording: the recorder itself never overwrites one.
    recording.unlink(missing_ok=True)
    services = launcher.PIPELINE_ORDER
    http_port = free_ports(1)[0]
    print(
        f"\n1. {duration_s:g} s of simulated bronchoscopy (seed {seed}) at 10 fps through "
        f"{', '.join(services)}, each its own process over Zenoh, into {recording}; the observer uses "
        f"its '{DEMO_GAINS}' gains"
    )
    airway = write_airway(seed, out)
    print(
        f"   the simulated airway's map (what its CT would give): {airway}; the observer also localises in it"
    )
    commands = launcher.plan(
        f"sim:{seed}",
        services,
        str(recording),
        scope="demo",
        source_args=("--rate", "10", "--sim-duration", str(duration_s)),
        service_args={
            "observer": ("--http-port", str(http_port), "--gains", DEMO_GAINS, "--airway", str(airway)),
            "recorder": ("--airway", str(airway)),
        },
    )
    print(f"   while it runs, the fused pose is at http://127.0.0.1:{http_port}/pose (spec: /openapi.json)")
    print(f"   and the live view at {live_url(http_port)}: open it in a browser")
    watcher = RestWatcher(http_port)
    code = launcher.run(
        commands, None, str(out / "logs"), stop, started=watcher.start, restart=launcher.RestartPolicy()
    )
    answers = watcher.stop()
    (out / "rest_answers.json").write_text(json.dumps(answers, indent=1))
    if code != 0:
        return code
    print(format_info(recording_info(recording)))
    sheet = out / "demo_sheet.png"
    shown = contact_sheet(recording, sheet)
    print(
        f"\n2. {shown} frames with the tracked lumens (green, SORT ids) and the vanishing-point heading "
        f"(red cross): {sheet}"
    )
    print(f"\n3. {fused_summary(recording)}")
    print("\n4. against the simulator's truth (ATE after Sim(3); RPE over 10 frames):")
    for line in score_recording(recording, out):
        print(f"   {line}")
    print(f"   {score_map(recording, airway)}")
    print(
        f"\nrecording {recording}; plots {out / 'vo.png'}, {out / 'state.png'}; TUM files for evo "
        f"{out / 'vo.tum'}, {out / 'state.tum'}, {out / 'truth.tum'}; figures {out / 'scores.json'}; "
        f"logs {out / 'logs'}"
    )
    return 0
