"""``bronchovo replay``: re-run perception, VO and the observer on a recording (``evaluation.replay``)."""

from __future__ import annotations

from bronchovo.commands.options import WITH_DEFAULTS


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="re-run perception, VO and the observer on a recording's frames into a new recording",
        formatter_class=WITH_DEFAULTS,
    )
    p.add_argument("file", help="an MCAP recording with frames")
    p.add_argument("--out", required=True, help="the new recording")
    p.add_argument("--vo-backend", default=None, help="orb, sift or flow (default: the VO service's)")
    p.add_argument("--gains", default=None, help="observer gain preset (default: the observer service's)")
    p.add_argument("--speed-cue", default=None, help="observer speed cue (default: the observer service's)")


def run(args) -> int:
    from evaluation.offline import PipelineFlags
    from evaluation.replay import replay

    vo = ("--backend", args.vo_backend) if args.vo_backend else ()
    observer = (("--gains", args.gains) if args.gains else ()) + (
        ("--speed-cue", args.speed_cue) if args.speed_cue else ()
    )
    counts = replay(args.file, args.out, PipelineFlags(vo=vo, observer=observer))
    print(f"replayed {counts.get('frame', 0)} frames of {args.file} into {args.out}: {counts}")
    return 0
