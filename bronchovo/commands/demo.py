"""``bronchovo demo``: the main job on the built-in simulator, with no setup (``bronchovo.demo``)."""

from __future__ import annotations

import threading
from pathlib import Path

from bronchovo.commands.options import WITH_DEFAULTS
from shared.service import install_stop_handlers


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo", help="the main job on the built-in simulator, no setup", formatter_class=WITH_DEFAULTS
    )
    p.add_argument("--out", default="bronchovo-demo", help="folder for the recording, logs and pictures")
    p.add_argument("--seed", type=int, default=0, help="simulated airway and fly-through")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of simulated bronchoscopy")


def run(args) -> int:
    from bronchovo.demo import run_demo

    stop = threading.Event()
    install_stop_handlers(stop)
    return run_demo(Path(args.out), args.seed, args.duration, stop)
