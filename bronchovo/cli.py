"""The ``bronchovo`` console script: one verb per module of ``bronchovo.commands``, dispatched by name."""

from __future__ import annotations

import argparse
import logging
import sys

from bronchovo.commands import bench, calibrate, demo, export, health, record, replay, sim, train, up
from bronchovo.commands import eval as evaluate
from shared.errors import EXIT_CONFIG, BronchovoError, ConfigError
from shared.service import setup_logging

log = logging.getLogger("bronchovo")

# Each verb's module (``add_parser(sub)``, ``run(args) -> int``), in the order `bronchovo --help` lists them.
COMMANDS = {
    "demo": demo,
    "up": up,
    "record": record,
    "bench": bench,
    "sim": sim,
    "train": train,
    "eval": evaluate,
    "replay": replay,
    "health": health,
    "calibrate": calibrate,
    "export": export,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bronchovo", description="vision-only bronchoscope navigation")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="verb", required=True)
    for command in COMMANDS.values():
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        return COMMANDS[args.verb].run(args)
    except ConfigError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    except BronchovoError as exc:
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
