"""``bronchovo eval``: ATE and RPE of an estimate against a reference (``evaluation.trajectory_eval``)."""

from __future__ import annotations

from bronchovo.commands.options import WITH_DEFAULTS, add_json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="ATE (after Sim(3)) and RPE of an estimate against a reference: TUM files or an MCAP recording",
        formatter_class=WITH_DEFAULTS,
    )
    p.add_argument("--est", default=None, metavar="TUM", help="estimated trajectory (TUM file)")
    p.add_argument("--ref", default=None, metavar="TUM", help="reference trajectory (TUM file)")
    p.add_argument(
        "--mcap", default=None, metavar="FILE", help="a recording: estimate and truth from its streams"
    )
    p.add_argument("--estimate", choices=("state", "vo"), default="state", help="with --mcap: which stream")
    p.add_argument("--max-diff", type=float, default=0.02, metavar="S", help="TUM association tolerance")
    p.add_argument("--delta", type=int, default=10, help="RPE delta in frames")
    p.add_argument("--delta-s", type=float, default=None, metavar="S", help="RPE delta in seconds instead")
    add_json(p, "write every figure as JSON")
    p.add_argument("--plot", default=None, metavar="PNG", help="trajectory views and error over time")


def run(args) -> int:
    from evaluation.trajectory_eval import main as evaluate

    return evaluate(args)
