"""``bronchovo record``: inspect recordings."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser("record", help="inspect recordings")
    verbs = p.add_subparsers(dest="record_verb", required=True)
    info = verbs.add_parser("info", help="channels, message counts, time span and rates of an MCAP file")
    info.add_argument("file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args) -> int:
    from services.recorder.info import format_info, recording_info

    info = recording_info(args.file)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0
