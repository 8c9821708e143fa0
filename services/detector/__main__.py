"""Detect airway lumens in frames with YOLOv8, track them with SORT, publish `lumens`."""

from __future__ import annotations

from services.detector.core import DetectorCore
from services.detector.model import DetectorParams, LumenDetector
from services.detector.service import run
from services.detector.sort import SortParams
from shared.paths import default_weights
from shared.service import exit_process, serve, service_parser
from shared.torch_device import DEVICE_CHOICES_HELP

DEFAULT_WEIGHTS = default_weights("detector")


def build_parser():
    parser = service_parser("detector", __doc__)
    parser.add_argument(
        "--weights", default=str(DEFAULT_WEIGHTS), help="YOLOv8 weights: ultralytics .pt or .onnx"
    )
    parser.add_argument(
        "--backend", choices=("torch", "onnx"), default=None, help="default: by the file suffix"
    )
    parser.add_argument("--device", default="auto", help=f"where the network runs: {DEVICE_CHOICES_HELP}")
    parser.add_argument("--conf", type=float, default=0.25, help="detection confidence threshold")
    parser.add_argument("--iou", type=float, default=0.5, help="NMS overlap threshold")
    parser.add_argument("--imgsz", type=int, default=256, help="network input size")
    parser.add_argument("--threads", type=int, default=1, help="inference threads (2 cores are shared)")
    parser.add_argument("--max-age", type=int, default=3, help="SORT: frames a lost track survives")
    parser.add_argument("--min-hits", type=int, default=3, help="SORT: hits before a track is reported")
    parser.add_argument("--iou-threshold", type=float, default=0.2, help="SORT: association IoU")
    return parser


def build_core(args) -> DetectorCore:
    """The service's pure core from its flags (the offline pipeline builds it the same way)."""
    detector = LumenDetector(
        args.weights,
        args.backend,
        DetectorParams(args.imgsz, args.conf, args.iou, threads=args.threads),
        device=args.device,
    )
    return DetectorCore(detector, SortParams(args.max_age, args.min_hits, args.iou_threshold))


def make_run(args):
    core = build_core(args)
    return lambda bus, stop: run(bus, core, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("detector", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
