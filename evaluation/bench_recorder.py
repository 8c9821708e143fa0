"""``bronchovo bench recorder``: does the recorder keep up with raw frames plus small streams?

The recorder runs as its real service process; this process publishes paced
BGR8 frames with a truth pose and a looming message per frame, then stops the
recorder with SIGINT and counts what the file holds against what was sent.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from evaluation.loopback import open_session
from services.recorder.info import recording_info
from shared.bus import ZenohBus
from shared.camera import Intrinsics
from shared.keys import KeySpace
from shared.messages import Frame, Looming, Stream, TruthPose, TruthSource
from shared.processes import free_ports


def main(seconds: float, fps: float, width: int, height: int, compression: str, json_path: str | None) -> int:
    keys = KeySpace(scope=f"benchrec{int(time.time())}")
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    out = Path(tempfile.mkdtemp(prefix="bronchovo-bench-")) / "bench.mcap"
    recorder = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.recorder",
            "--listen",
            endpoint,
            "--scope",
            keys.scope,
            "--out",
            str(out),
            "--compression",
            compression,
            "--log-level",
            "WARNING",
        ],
    )
    K = Intrinsics.default_for(width, height).K
    rng = np.random.default_rng(0)
    # Mucosa-like content: smooth with noise, so compression has real work to do.
    base = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    sent = {Stream.FRAME: 0, Stream.TRUTH: 0, Stream.LOOMING: 0}
    try:
        with open_session(connect=[endpoint]) as session:
            bus = ZenohBus(session, keys, "bench-recorder")
            missing = bus.wait_for(("recorder",), 15.0, threading.Event())
            if missing:
                print("bench recorder: the recorder did not come up")
                return 1
            time.sleep(0.3)
            n = int(seconds * fps)
            t0 = time.monotonic()
            for seq in range(n):
                due = t0 + seq / fps
                time.sleep(max(0.0, due - time.monotonic()))
                stamp = time.time_ns()
                image = np.roll(base, seq, axis=1)
                bus.publish(Stream.FRAME, Frame.from_image(image, seq=seq, stamp_ns=stamp, K=K))
                bus.publish(Stream.TRUTH, TruthPose(seq, stamp, np.eye(4), TruthSource.SIM))
                bus.publish(Stream.LOOMING, Looming(seq, stamp, 1.0, 0.1, 3.0, 100, True))
                for s in sent:
                    sent[s] += 1
            achieved_fps = n / (time.monotonic() - t0)
            time.sleep(1.0)
            bus.close()
    finally:
        recorder.send_signal(signal.SIGINT)
        code = recorder.wait(10)
    info = recording_info(out)
    recorded = {s: info["channels"].get(keys.stream(s), {}).get("count", 0) for s in sent}
    mb = sum(c["bytes"] for c in info["channels"].values()) / 1e6
    print(
        f"bench recorder: {width}x{height} BGR8 at {fps:g} fps for {seconds:g} s ({achieved_fps:.1f} fps "
        f"achieved), {compression} chunks; {mb / seconds:.1f} MB/s into {out} (recorder exit {code})"
    )
    for s in sent:
        print(
            f"  {s.value:<8} published {sent[s]:>6}  recorded {recorded[s]:>6}  lost {sent[s] - recorded[s]}"
        )
    lossless = all(recorded[s] == sent[s] for s in sent)
    print(f"kept up without loss: {'yes' if lossless else 'NO'}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(
                {
                    "sent": {s.value: v for s, v in sent.items()},
                    "recorded": {s.value: v for s, v in recorded.items()},
                    "achieved_fps": achieved_fps,
                    "MB_per_s": mb / seconds,
                    "lossless": lossless,
                },
                f,
                indent=2,
            )
    out.unlink(missing_ok=True)
    return 0 if code == 0 else 1
