"""Flags and help texts that several commands share."""

from __future__ import annotations

import argparse

# Flags with a default show it in their help.
WITH_DEFAULTS = argparse.ArgumentDefaultsHelpFormatter

# The simulator's appearance presets (sim.render.LOOKS; not imported here, to keep the CLI light).
LOOK_HELP = "default, or phantom (a smooth silicone phantom with wet specular highlights)"


def add_json(p: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--json FILE``: where a command also writes its figures."""
    p.add_argument("--json", default=None, metavar="FILE", help=help)
