"""Monocular frame-to-frame VO (orb, sift or KLT flow; essential matrix, then PnP against a triangulated
map) on `vo`, and the looming insertion-speed cue on `looming`. Depth maps, when the depth service
runs, put the VO in millimetres and give the depth-aware speed cue. With ``--loops`` it recognises
places it has been before and publishes poses corrected by a pose graph (services/vo/loops.py)."""

from __future__ import annotations

from services.vo.core import VoCore
from services.vo.features import BACKENDS
from services.vo.looming import LoomingConfig
from services.vo.loops import LoopConfig
from services.vo.odometry import VoConfig
from services.vo.service import run
from shared.service import exit_process, serve, service_parser


def build_parser():
    parser = service_parser("vo", __doc__)
    parser.add_argument("--backend", choices=BACKENDS, default=VoConfig.backend, help="feature backend")
    parser.add_argument(
        "--looming-rotation",
        choices=("depth", "vo", "none"),
        default=LoomingConfig.rotation,
        help="how the rotation between frames is removed from the looming flow",
    )
    parser.add_argument(
        "--depth-scale-gain",
        type=float,
        default=VoConfig.depth_scale_gain,
        help="how far each keyframe pulls the map's scale to the depth map's (0: triangulation only)",
    )
    parser.add_argument(
        "--loops",
        action="store_true",
        help="close loops when the scope revisits a place, and publish the pose-graph-corrected poses",
    )
    return parser


def build_core(args) -> VoCore:
    """The service's pure core from its flags (the offline pipeline builds it the same way)."""
    config = VoConfig(backend=args.backend, depth_scale_gain=args.depth_scale_gain)
    loops = LoopConfig() if args.loops else None
    return VoCore(config, LoomingConfig(rotation=args.looming_rotation), loops)


def make_run(args):
    import cv2

    cv2.setNumThreads(1)  # two cores are shared by every service
    core = build_core(args)
    return lambda bus, stop: run(bus, core, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("vo", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
