"""Headless Chromium for the live page, as its browser test and ``bench live`` drive it (Playwright).

Debian's ``chromium`` package, run as a container runs it: as root (no sandbox), with software
WebGL for three.js, and with its background networking off, since this machine's network is
closed and Chromium's own connections would only be refused.
"""

from __future__ import annotations

import shutil

CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
)


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def playwright_missing() -> str | None:
    """Why a browser cannot be driven here, or None when it can."""
    if chromium_path() is None:
        return "no chromium on this machine (Debian's chromium package)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (the dev extra)"
    return None


def launch(playwright):
    """A headless Chromium browser from a ``sync_playwright()`` context."""
    return playwright.chromium.launch(
        executable_path=chromium_path(), args=list(CHROMIUM_ARGS), headless=True
    )
