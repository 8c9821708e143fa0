"""The observer's REST app on real uvicorn, for the tests of its API and of the live page."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import httpx

from services.observer.api import TrajectoryLog, create_app
from services.observer.service import RestServer
from shared.processes import free_ports


def fake_health() -> dict:
    """What the app's health callback returns: the observer ok and one live service."""
    return {"observer": {"status": "ok"}, "services": {"vo": {"alive": True, "stats": None}}}


@contextlib.contextmanager
def api_client(
    trajectory: TrajectoryLog, now_ns: int = 0, token: str | None = None
) -> Iterator[httpx.Client]:
    """A client of the app on real uvicorn; with ``token``, the app requires it."""
    app = create_app(trajectory, fake_health, clock_ns=lambda: now_ns, token=token)
    with (
        RestServer(app, "127.0.0.1", free_ports(1)[0]) as server,
        httpx.Client(base_url=server.address) as client,
    ):
        yield client
