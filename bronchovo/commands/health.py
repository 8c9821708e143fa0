"""``bronchovo health``: whether the named services are alive on the bus (``bronchovo.health``)."""

from __future__ import annotations

from bronchovo.commands.options import WITH_DEFAULTS


def add_parser(sub) -> None:
    from bronchovo.health import add_arguments

    p = sub.add_parser(
        "health",
        help="exit 0 when the named services are alive on the bus (and --rest URL answers 200)",
        formatter_class=WITH_DEFAULTS,
    )
    add_arguments(p)


def run(args) -> int:
    from bronchovo.health import check

    return check(args)
