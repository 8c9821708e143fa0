"""Record every stream of a scope to MCAP (one channel per key, msgpack payloads)."""

from __future__ import annotations

from services.recorder.service import RecorderConfig, run
from services.recorder.writer import RecordingOptions
from shared.service import exit_process, serve, service_parser


def build_parser():
    parser = service_parser("recorder", __doc__)
    parser.add_argument("--out", required=True, help="MCAP file to write (its folder must exist)")
    parser.add_argument("--chunk-bytes", type=int, default=1 << 20, help="close a chunk past this size")
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=0.5,
        help="seconds between chunk flushes: the most a SIGKILL can lose",
    )
    parser.add_argument("--max-bytes", type=int, default=None, help="rotate files past this size")
    parser.add_argument("--max-seconds", type=float, default=None, help="rotate files after this long")
    parser.add_argument(
        "--compression", choices=("zstd", "lz4", "none"), default="lz4", help="chunk compression"
    )
    parser.add_argument("--queue", type=int, default=256, help="messages buffered while the disk is slow")
    parser.add_argument(
        "--no-foxglove", action="store_true", help="raw msgpack channels only, no Foxglove views"
    )
    parser.add_argument(
        "--airway",
        default=None,
        metavar="FILE",
        help="the observer's airway map: drawn in the Foxglove views, with the tip's map pose in it",
    )
    return parser


def make_run(args):
    config = RecorderConfig(
        out=args.out,
        options=RecordingOptions(
            args.chunk_bytes, args.flush_interval, args.max_bytes, args.max_seconds, args.compression
        ),
        queue=args.queue,
        settings=vars(args),
        foxglove=not args.no_foxglove,
    )
    airway = None
    if args.airway and config.foxglove:
        from shared.airway_map import AirwayMap

        airway = AirwayMap.load(args.airway)
    return lambda bus, stop: run(bus, config, stop, airway)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("recorder", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
