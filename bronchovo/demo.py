"""``bronchovo demo``: a simulated bronchoscopy through the whole pipeline.

The simulator streams a fly-through over Zenoh; the detector, depth, VO,
observer and recorder services run as their own processes, the observer
serving REST; then the recording is read back: a contact sheet shows what the
pipeline saw, the tracked lumens (green, with their SORT ids) and the
vanishing-point heading (red cross), and a summary says what the observer fused.
"""

from __future__ import annotations

import collections
import threading
from pathlib import Path

import cv2
import numpy as np

from bronchovo import launcher
from services.recorder.info import format_info, recording_info
from services.recorder.reading import iter_recorded
from shared.messages import Frame, FusedState, Heading, LumenTracks, Stream
from sim.outputs import draw_box

STILL_TO_COME = "scoring the fused trajectory against the truth, ATE and RPE (issue #6)"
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
        return "\n3. the observer published no fused state (see logs/observer.log)"
    statuses = collections.Counter(s.status.value for s in states)
    last = states[-1]
    counts = ", ".join(f"{k} {v}" for k, v in statuses.items())
    return (
        f"\n3. the observer fused {len(states)} frames ({counts}); "
        f"last tip position {np.round(last.p_hat, 1).tolist()} mm, insertion speed {last.v_hat:.1f} mm/s"
    )


def run_demo(out: Path, seed: int, duration_s: float, stop: threading.Event) -> int:
    out.mkdir(parents=True, exist_ok=True)
    print("bronchovo demo: a simulated bronchoscopy through the whole pipeline")
    recording = out / "demo.mcap"
    services = launcher.PIPELINE_ORDER
    http_port = launcher.free_ports(1)[0]
    print(
        f"\n1. {duration_s:g} s of simulated bronchoscopy (seed {seed}) at 10 fps through "
        f"{', '.join(services)}, each its own process over Zenoh, into {recording} ..."
    )
    commands = launcher.plan(
        f"sim:{seed}",
        services,
        str(recording),
        scope="demo",
        source_args=("--rate", "10", "--sim-duration", str(duration_s)),
        service_args={"observer": ("--http-port", str(http_port))},
    )
    print(f"   while it runs, the fused pose is at http://127.0.0.1:{http_port}/pose")
    code = launcher.run(commands, None, str(out / "logs"), stop)
    if code != 0:
        return code
    print(format_info(recording_info(recording)))
    sheet = out / "demo_sheet.png"
    shown = contact_sheet(recording, sheet)
    print(
        f"\n2. {shown} frames with the tracked lumens (green, SORT ids) and the vanishing-point heading "
        f"(red cross): {sheet}"
    )
    print(fused_summary(recording))
    print(f"\nStill to come: {STILL_TO_COME}.")
    return 0
