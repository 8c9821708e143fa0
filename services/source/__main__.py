"""Publish frames from an image folder, a video file, a camera or an MCAP recording.

With --truth-csv, also publish an EM tracker's poses on `truth`, aligned to the
frames by time.
"""

from __future__ import annotations

from services.source.core import FrameSourceConfig
from services.source.pacing import Rate
from services.source.service import SPEC_HELP, SimSourceOptions, SourceConfig, run
from shared.camera import parse_size
from shared.messages import FrameEncoding, parse_streams
from shared.service import exit_process, serve, service_parser
from shared.trajectory import read_tum


def build_parser():
    parser = service_parser("source", __doc__)
    parser.add_argument("--source", required=True, help=SPEC_HELP)
    parser.add_argument(
        "--rate",
        default="orig",
        help="orig (the source's own timing; 10 fps for an image folder), max, or fps",
    )
    parser.add_argument("--speed", type=float, default=1.0, help="time scale for --rate orig")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument(
        "--encoding",
        choices=[e.value for e in FrameEncoding],
        default="bgr8",
        help="how decoded images are published (JPEG files pass through as JPEG)",
    )
    parser.add_argument(
        "--intrinsics",
        default=None,
        help="JSON with width, height, fx, fy, cx, cy (or K); default: a typical scope",
    )
    parser.add_argument(
        "--truth-csv",
        default=None,
        help="EM tracker poses, TUM columns t x y z qx qy qz qw (s, mm), CSV or spaces",
    )
    parser.add_argument(
        "--truth-offset",
        type=float,
        default=0.0,
        help="seconds added to a frame's media time to get the tracker's time",
    )
    parser.add_argument(
        "--replay-streams", default="frame,truth", help="for mcap: which recorded streams to republish"
    )
    parser.add_argument(
        "--restamp",
        action="store_true",
        help="for mcap: give replayed frames fresh stamps (for live latency)",
    )
    parser.add_argument("--sim-duration", type=float, default=60.0, help="for sim: seconds of fly-through")
    parser.add_argument("--sim-fps", type=float, default=10.0, help="for sim: frames per simulated second")
    parser.add_argument("--sim-size", default="256x256", help="for sim: image size WxH")
    parser.add_argument("--sim-randomize", action="store_true", help="for sim: domain-randomised appearance")
    parser.add_argument(
        "--wait-for", default="", help="comma-separated services to see alive before the first frame"
    )
    parser.add_argument("--wait-timeout", type=float, default=10.0, help="seconds to wait for them")
    return parser


def make_run(args):
    config = SourceConfig(
        spec=args.source,
        rate=Rate.parse(args.rate, args.speed),
        loop=args.loop,
        max_frames=args.max_frames,
        frame_source=FrameSourceConfig(
            intrinsics_path=args.intrinsics,
            encoding=FrameEncoding(args.encoding),
            truth=read_tum(args.truth_csv) if args.truth_csv else None,
            truth_offset_s=args.truth_offset,
            restamp=args.restamp,
        ),
        replay_streams=parse_streams(args.replay_streams),
        sim=SimSourceOptions(args.sim_duration, args.sim_fps, parse_size(args.sim_size), args.sim_randomize),
        wait_for=tuple(s for s in args.wait_for.split(",") if s),
        wait_timeout_s=args.wait_timeout,
    )
    return lambda bus, stop: run(bus, config, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("source", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
