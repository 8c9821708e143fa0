"""The fuzz folder's session summary: how many cases each target tried (for the issue notes)."""

from __future__ import annotations

import json
import os

import pytest

from tests.fuzz.harness import CASES, REPORT_ENV, SECONDS, long_run


def pytest_collection_modifyitems(config, items) -> None:
    # hypothesis imports mypy_extensions while it reports a failing case, which warns; with warnings as
    # errors that hid the failure behind an INTERNALERROR.
    marks = [
        pytest.mark.filterwarnings("ignore:mypy_extensions.TypedDict is deprecated:DeprecationWarning"),
        pytest.mark.filterwarnings("ignore:Generating overly large repr"),
    ]
    for item in items:
        if "tests/fuzz/" in item.nodeid:
            for mark in marks:
                item.add_marker(mark)


def pytest_terminal_summary(terminalreporter) -> None:
    if not CASES:
        return
    n = long_run()
    mode = f"long run, {n} examples per test" if n else "default run, derandomised"
    terminalreporter.section(f"fuzz cases per target ({mode})")
    for target in sorted(CASES):
        terminalreporter.write_line(f"{target:42s} {CASES[target]:8d} cases {SECONDS[target]:8.1f} s")
    terminalreporter.write_line(f"{'total':42s} {sum(CASES.values()):8d} cases")
    path = os.environ.get(REPORT_ENV)
    if path:
        report = {
            "mode": mode,
            "examples_per_test": n,
            "targets": {t: {"cases": CASES[t], "seconds": round(SECONDS[t], 2)} for t in sorted(CASES)},
        }
        with open(path, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2)
