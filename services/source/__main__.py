"""Publish frames from an image folder, a video file, a camera or an MCAP recording.

With --truth-csv, also publish an EM tracker's poses on `truth`, aligned to the
frames by time.
"""

from __future__ import annotations

from services.source.core import FrameSourceConfig
from services.source.frame_prep import DEINTERLACE_MODES, FramePrepConfig
from services.source.pacing import Rate
from services.source.readers import CAMERA_BACKENDS, CaptureOptions
from services.source.service import SPEC_HELP, SimSourceOptions, SourceConfig, default_fov, run
from shared.camera import parse_size
from shared.fov import parse_roi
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
        "--fov",
        default=None,
        help="the field of view: auto (found from the first frames; the default for images, video and "
        "camera), none (the whole frame), or a mask FILE (an image, white = valid, or JSON with "
        '"polygon" or "circle" in px of the frame after --roi and undistortion)',
    )
    parser.add_argument(
        "--roi",
        default=None,
        metavar="X,Y,W,H",
        help="use only this part of the frame as received (a side-by-side recording); --intrinsics "
        "and --fov FILE then describe that part",
    )
    parser.add_argument(
        "--deinterlace",
        choices=DEINTERLACE_MODES,
        default="auto",
        help="PAL/NTSC fields: auto (when the first frames are combed), on, off",
    )
    parser.add_argument(
        "--max-side",
        type=int,
        default=FramePrepConfig.max_side,
        help="a larger field of view is scaled down to this many px squared of valid pixels (0: never)",
    )
    parser.add_argument(
        "--no-overlays", action="store_true", help="do not look for burnt-in graphics to mask"
    )
    parser.add_argument("--size", default=None, help="for camera: the capture size to ask for, WxH")
    parser.add_argument("--fps", type=float, default=None, help="for camera: the frame rate to ask for")
    parser.add_argument(
        "--backend", choices=sorted(CAMERA_BACKENDS), default="any", help="for camera: OpenCV's capture API"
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
        "--sim-ray-stride",
        type=int,
        default=SimSourceOptions.ray_stride,
        help="for sim: one ray per NxN pixels, the shading interpolated: 2 renders about 2.6x as fast, "
        "with less texture detail (1: the exact render)",
    )
    parser.add_argument(
        "--wait-for", default="", help="comma-separated services to see alive before the first frame"
    )
    parser.add_argument("--wait-timeout", type=float, default=10.0, help="seconds to wait for them")
    return parser


def prep_config(args) -> FramePrepConfig:
    """What the source does to each captured image (module frame_prep): from the flags and the spec."""
    fov = args.fov or default_fov(args.source)
    deinterlace = args.deinterlace
    if args.source.startswith(("sim:", "mcap:")) and deinterlace == "auto":
        deinterlace = "off"  # rendered or replayed frames never come through a capture card
    return FramePrepConfig(
        fov=fov,
        roi_xywh=parse_roi(args.roi) if args.roi else None,
        deinterlace=deinterlace,
        overlays=not args.no_overlays,
        max_side=args.max_side or None,
    )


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
            prep=prep_config(args),
        ),
        replay_streams=parse_streams(args.replay_streams),
        sim=SimSourceOptions(
            args.sim_duration,
            args.sim_fps,
            parse_size(args.sim_size),
            args.sim_randomize,
            args.sim_ray_stride,
        ),
        capture=CaptureOptions(parse_size(args.size) if args.size else None, args.fps, args.backend),
        wait_for=tuple(s for s in args.wait_for.split(",") if s),
        wait_timeout_s=args.wait_timeout,
    )
    return lambda bus, stop: run(bus, config, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("source", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
