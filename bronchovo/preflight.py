"""What ``bronchovo up`` checks before it starts any service: the configuration errors that can be
seen from the launcher, each one ``ConfigError`` line naming the problem.

A service that meets a configuration error only once it runs (a camera that will not open is a
``SourceError``, not this) stops with ``EXIT_CONFIG`` and the launcher does not restart it; these
checks catch the common cases a second earlier and before five other processes have started.
"""

from __future__ import annotations

import socket
from collections.abc import Iterable
from pathlib import Path

from shared.errors import ConfigError
from shared.paths import DEFAULT_WEIGHT_FILES, default_weights


def check_port_free(host: str, port: int, what: str) -> None:
    """A TCP port this run will listen on must not be taken already (SO_REUSEADDR, as uvicorn binds)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ConfigError(
                f"{what}: {host}:{port} cannot be used ({exc.strerror}); is another run up?"
            ) from None


def check_file(path: str | Path, what: str) -> None:
    if not Path(path).is_file():
        raise ConfigError(f"{what} not found: {path}")


def check_up(
    services: Iterable[str],
    source: str | None,
    *,
    http_host: str = "127.0.0.1",
    http_port: int | None = None,
    foxglove_port: int | None = None,
    listen_host: str = "127.0.0.1",
    ports: list[int] | None = None,
    files: dict[str, str] | None = None,
    folders: dict[str, str] | None = None,
    airway: str | None = None,
    intrinsics: str | None = None,
    fov: str | None = None,
    roi: str | None = None,
) -> None:
    """Every check that applies to the services this host runs; raises the first ConfigError.

    ``ports`` are the fixed Zenoh ports (``--port-base``); free ones are picked otherwise.
    ``files`` and ``folders`` map a description to a path that must exist (the folder a recording
    goes into); ``airway``, the observer's map, must load; the source's ``intrinsics`` must load,
    a ``fov`` mask file must be there and ``roi`` must parse.
    """
    services = tuple(services)
    if "source" in services and source:
        from services.source.service import check_spec

        check_spec(source)
        check_source_options(intrinsics, fov, roi)
    for name in DEFAULT_WEIGHT_FILES:
        if name in services:  # `up` passes no --weights: each loads the shipped ones
            check_file(default_weights(name), f"{name} weights")
    if "observer" in services and http_port:
        check_port_free(http_host, http_port, "the observer's REST port (--http-port)")
    if "observer" in services and foxglove_port:
        check_port_free(http_host, foxglove_port, "the observer's Foxglove port (--foxglove-port)")
    for port in ports or ():
        check_port_free(listen_host, port, "a Zenoh port (--port-base)")
    for what, path in (files or {}).items():
        check_file(path, what)
    for what, path in (folders or {}).items():
        if not Path(path).is_dir():
            raise ConfigError(f"{what} not found: {path}")
    if airway and "observer" in services:  # read whole: an inconsistent map is refused here, not later
        from shared.airway_map import AirwayMap

        AirwayMap.load(airway)


def check_source_options(intrinsics: str | None, fov: str | None, roi: str | None) -> None:
    """The source's camera and frame options, as far as they can be checked before a frame arrives."""
    if intrinsics:
        from shared.camera import Intrinsics

        Intrinsics.load(intrinsics)
    if fov and fov not in ("auto", "none") and not Path(fov).is_file():
        raise ConfigError(f"--fov {fov}: file not found (or give auto or none)")
    if roi:
        from shared.fov import parse_roi

        parse_roi(roi)
