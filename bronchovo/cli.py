"""The ``bronchovo`` console script. Each verb parses its flags here and calls into the packages."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading

from shared.errors import BronchovoError
from shared.service import install_stop_handlers, setup_logging

log = logging.getLogger("bronchovo")

# Verbs whose issue has not landed yet. They say so and fail, rather than pretend.
NOT_BUILT = {
    "sim": "the airway simulator (issue #3)",
    "train": "detector and depth training (issue #4)",
    "eval": "ATE/RPE evaluation (issue #6)",
}


def _add_up(sub) -> None:
    from bronchovo.launcher import PIPELINE_ORDER

    p = sub.add_parser(
        "up",
        help="start the pipeline, each service in its own process",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--source", required=True, help="images:DIR | video:FILE | camera:INDEX | mcap:FILE")
    p.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(PIPELINE_ORDER)}")
    p.add_argument("--record", default=None, metavar="FILE", help="also run the recorder into this MCAP")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--scope", default="default", help="scope id of this run's keys")
    p.add_argument("--prefix", default="bronchovo", help="key prefix")
    p.add_argument("--rate", default=None, help="source rate: orig, max or fps")
    p.add_argument("--max-frames", type=int, default=None, help="source stops after this many frames")
    p.add_argument("--log-dir", default=None, help="where each child's log goes (default: a temp folder)")
    p.add_argument("--dry-run", action="store_true", help="print the exact commands and exit")


def _cmd_up(args) -> int:
    from bronchovo import launcher

    source_args: list[str] = []
    if args.rate:
        source_args += ["--rate", args.rate]
    if args.max_frames is not None:
        source_args += ["--max-frames", str(args.max_frames)]
    only = tuple(s.strip() for s in args.only.split(",") if s.strip()) if args.only else None
    commands = launcher.plan(
        args.source, only, args.record, scope=args.scope, prefix=args.prefix, source_args=tuple(source_args)
    )
    if args.dry_run:
        for command in commands:
            print(command.shell())
        return 0
    stop = threading.Event()
    install_stop_handlers(stop)
    return launcher.run(commands, args.duration, args.log_dir, stop)


def _add_record(sub) -> None:
    p = sub.add_parser("record", help="inspect recordings")
    verbs = p.add_subparsers(dest="record_verb", required=True)
    info = verbs.add_parser("info", help="channels, message counts, time span and rates of an MCAP file")
    info.add_argument("file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _cmd_record(args) -> int:
    from services.recorder.info import format_info, recording_info

    info = recording_info(args.file)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print what they measured")
    verbs = p.add_subparsers(dest="bench_verb", required=True)
    bus = verbs.add_parser(
        "bus",
        help="our bus layer against raw zenoh-python: latency and throughput",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    bus.add_argument("--sizes", default="1000,200000,1000000", help="payload sizes in bytes")
    bus.add_argument("--n", type=int, default=300, help="round trips per size for latency")
    bus.add_argument("--burst", type=int, default=300, help="messages per size for throughput")
    bus.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    rec = verbs.add_parser(
        "recorder",
        help="can the recorder keep up with 30 fps 640x480 raw frames?",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    rec.add_argument("--seconds", type=float, default=10.0)
    rec.add_argument("--fps", type=float, default=30.0)
    rec.add_argument("--size", default="640x480", help="frame size WxH")
    rec.add_argument("--compression", choices=("zstd", "lz4", "none"), default="lz4")
    rec.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")


def _cmd_bench(args) -> int:
    if args.bench_verb == "bus":
        from evaluation.bench_bus import main as bench

        return bench([int(s) for s in args.sizes.split(",")], args.n, args.burst, args.json)
    from evaluation.bench_recorder import main as bench

    width, height = (int(v) for v in args.size.lower().split("x"))
    return bench(args.seconds, args.fps, width, height, args.compression, args.json)


def _cmd_demo(args) -> int:
    from bronchovo.launcher import AVAILABLE, PIPELINE_ORDER

    print("bronchovo demo: the pipeline as it stands today")
    for name in PIPELINE_ORDER:
        print(f"  {name:<9} {'ready' if name in AVAILABLE else 'not built yet'}")
    for verb, what in NOT_BUILT.items():
        print(f"  missing: {what} (`bronchovo {verb}`)")
    print("The full demo (simulated fly-through -> fused pose) needs the simulator and the perception")
    print("and observer services. Until they land, the demo checks the streaming backbone on this")
    print("machine: our bus against raw Zenoh over loopback.\n")
    from evaluation.bench_bus import main as bench

    return bench([1000, 200_000], 50, 50, None)


def _not_built(verb: str):
    def command(_args) -> int:
        log.error("`bronchovo %s` is not built yet: it lands with %s", verb, NOT_BUILT[verb])
        return 2

    return command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bronchovo", description="vision-only bronchoscope navigation")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="verb", required=True)
    sub.add_parser("demo", help="the main job on the built-in simulator, no setup")
    _add_up(sub)
    _add_record(sub)
    _add_bench(sub)
    for verb, what in NOT_BUILT.items():
        p = sub.add_parser(verb, help=f"not built yet: {what}")
        p.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


COMMANDS = {"demo": _cmd_demo, "up": _cmd_up, "record": _cmd_record, "bench": _cmd_bench}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    command = COMMANDS.get(args.verb) or _not_built(args.verb)
    try:
        return command(args)
    except BronchovoError as exc:
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
