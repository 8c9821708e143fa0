"""The paper's high-gain observer: fuses each frame's VO position, vanishing-point heading and looming
speed cue into the tip state on `state`; serves it over REST (/pose, /trajectory, /health, OpenAPI at
/openapi.json) and answers Zenoh queries on <prefix>/<scope>/latest/state."""

from __future__ import annotations

import sys
import typing

from services.observer.core import ObserverConfig, ObserverCore, SpeedCue, TrajectoryLog
from services.observer.estimator import PRESETS, ObserverGains
from services.observer.service import RestServer, health_report, run
from shared.service import serve, service_parser


def build_parser():
    parser = service_parser("observer", __doc__)
    defaults = ObserverConfig()
    parser.add_argument("--gains", choices=tuple(PRESETS), default="paper", help="observer gain preset")
    parser.add_argument(
        "--speed-cue", choices=typing.get_args(SpeedCue), default=defaults.speed_cue, help="looming cue used"
    )
    parser.add_argument("--join-timeout", type=float, default=defaults.join_timeout_s, metavar="S")
    parser.add_argument("--stale-after", type=float, default=defaults.stale_after_s, metavar="S")
    parser.add_argument("--http-host", default="127.0.0.1", help="REST bind address")
    parser.add_argument("--http-port", type=int, default=8080, help="REST port")
    parser.add_argument("--no-http", action="store_true", help="do not serve REST")
    return parser


def build_core(args, clock=None) -> ObserverCore:
    """The service's pure core from its flags (the offline pipeline builds it the same way)."""
    config = ObserverConfig(
        gains=ObserverGains.preset(args.gains),
        speed_cue=args.speed_cue,
        join_timeout_s=args.join_timeout,
        stale_after_s=args.stale_after,
    )
    return ObserverCore(config) if clock is None else ObserverCore(config, clock=clock)


def make_run(args):
    core = build_core(args)
    config = core.config
    trajectory = TrajectoryLog()

    def run_with_rest(bus, stop):
        if args.no_http:
            return run(bus, core, trajectory, stop)
        from services.observer.api import create_app

        app = create_app(
            trajectory,
            lambda: health_report(bus, core, trajectory),
            stale_after_s=config.stale_after_s,
            lost_after_s=config.lost_after_s,
        )
        with RestServer(app, args.http_host, args.http_port):
            run(bus, core, trajectory, stop)

    return run_with_rest


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("observer", args, lambda: make_run(args))


if __name__ == "__main__":
    sys.exit(main())
