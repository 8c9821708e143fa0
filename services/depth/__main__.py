"""Estimate depth per frame (a trained U-Net, or photometric), publish `depth`, and join each frame's
lumens into the paper's vanishing-point heading, published on `heading`."""

from __future__ import annotations

from services.depth.core import DepthCore
from services.depth.service import run
from shared.messages import DepthEncoding
from shared.paths import default_weights
from shared.service import exit_process, serve, service_parser
from shared.torch_device import DEVICE_CHOICES_HELP

DEFAULT_WEIGHTS = default_weights("depth")


def build_parser():
    parser = service_parser("depth", __doc__)
    parser.add_argument(
        "--method",
        choices=("network", "photometric"),
        default="network",
        help="network: the trained U-Net; photometric: weight-free 1/r^2 shading",
    )
    parser.add_argument(
        "--weights",
        default=str(DEFAULT_WEIGHTS),
        help="depth U-Net weights: .onnx (onnxruntime) or .pt (torch)",
    )
    parser.add_argument("--threads", type=int, default=1, help="the network's threads (2 cores are shared)")
    parser.add_argument("--device", default="auto", help=f"where the U-Net runs: {DEVICE_CHOICES_HELP}")
    parser.add_argument(
        "--encoding",
        choices=[e.value for e in DepthEncoding],
        default="float16",
        help="how depth maps travel",
    )
    return parser


def build_core(args) -> DepthCore:
    """The service's pure core from its flags (the offline pipeline builds it the same way)."""
    if args.method == "network":
        from services.depth.inference import load_depth_estimator

        estimate = load_depth_estimator(args.weights, args.threads, args.device)
    else:
        from services.depth.photometric import photometric_depth_mm as estimate
    return DepthCore(estimate, DepthEncoding(args.encoding))


def make_run(args):
    core = build_core(args)
    return lambda bus, stop: run(bus, core, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("depth", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
