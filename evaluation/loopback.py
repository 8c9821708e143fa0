"""Zenoh sessions on 127.0.0.1 for benchmarks and tests: peer mode, explicit endpoints, no multicast."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from shared.processes import free_ports
from shared.zenoh_config import build_zenoh_config


def loopback_settings(listen: list[str] = (), connect: list[str] = ()) -> dict:
    return {
        "mode": "peer",
        "connect": list(connect),
        "listen": list(listen),
        "config_file": None,
        "multicast": False,
        "cfg": [],
    }


def open_session(listen: list[str] = (), connect: list[str] = ()):
    import zenoh

    return zenoh.open(build_zenoh_config(loopback_settings(listen, connect)))


@contextlib.contextmanager
def session_pair() -> Iterator[tuple[object, object, str]]:
    """Two sessions joined over TCP on loopback: (listener, connector, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    with open_session(listen=[endpoint]) as a, open_session(connect=[endpoint]) as b:
        yield a, b, endpoint
