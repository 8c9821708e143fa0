"""The paper's high-gain observer: fuses each frame's VO position, vanishing-point heading and looming
speed cue into the tip state on `state`; serves it over REST (/pose, /trajectory, /health, OpenAPI at
/openapi.json) and answers Zenoh queries on <prefix>/<scope>/latest/state. REST binds to 127.0.0.1
unless --http-host says otherwise; with a token (--http-token-file, BRONCHOVO_API_TOKEN_FILE or
BRONCHOVO_API_TOKEN) every data endpoint needs `Authorization: Bearer <token>`, and on any other
address the observer refuses to start without one unless --http-no-auth is given."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import os
import typing
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from services.observer import checkpoint
from services.observer.api import TrajectoryLog
from services.observer.core import ObserverConfig, ObserverCore
from services.observer.estimator import PRESETS, ObserverGains
from services.observer.live import LiveFeed
from services.observer.measurements import SpeedCue
from services.observer.service import RestServer, health_report, run
from shared.api_token import TOKEN_ENV
from shared.api_token import api_token as read_api_token
from shared.errors import ConfigError
from shared.service import exit_process, serve, service_parser
from shared.zenoh_config import keyspace_from, zenoh_settings

log = logging.getLogger("services.observer")


def build_parser():
    parser = service_parser("observer", __doc__)
    defaults = ObserverConfig()
    parser.add_argument("--gains", choices=tuple(PRESETS), default="paper", help="observer gain preset")
    parser.add_argument(
        "--speed-cue", choices=typing.get_args(SpeedCue), default=defaults.speed_cue, help="looming cue used"
    )
    parser.add_argument("--join-timeout", type=float, default=defaults.join_timeout_s, metavar="S")
    parser.add_argument("--stale-after", type=float, default=defaults.stale_after_s, metavar="S")
    parser.add_argument("--http-host", default="127.0.0.1", help="REST bind address")
    parser.add_argument("--http-port", type=int, default=8080, help="REST port")
    parser.add_argument(
        "--foxglove-port",
        type=int,
        default=None,
        metavar="N",
        help="serve the recordings' Foxglove channels live on this port (foxglove-sdk); off by default",
    )
    parser.add_argument(
        "--foxglove-host", default="127.0.0.1", help="where --foxglove-port binds (loopback by default)"
    )
    parser.add_argument(
        "--no-live",
        action="store_true",
        help="no live page (/live): the observer then subscribes to no frames or lumens",
    )
    parser.add_argument("--no-http", action="store_true", help="do not serve REST")
    parser.add_argument(
        "--http-token-file",
        default=None,
        metavar="FILE",
        help="bearer token that REST requests must carry, read from FILE "
        f"(env {TOKEN_ENV['file']}, or the token itself in {TOKEN_ENV['value']})",
    )
    parser.add_argument(
        "--http-no-auth",
        action="store_true",
        help="serve REST without a token on a non-loopback --http-host (refused otherwise)",
    )
    parser.add_argument(
        "--checkpoint",
        default=None,
        metavar="FILE",
        help=f"where the estimate is checkpointed and resumed from after a restart (env {checkpoint.ENV}; "
        "default: one file per prefix and scope in the temp folder)",
    )
    parser.add_argument("--no-checkpoint", action="store_true", help="neither write nor resume a checkpoint")
    parser.add_argument(
        "--airway",
        default=None,
        metavar="FILE",
        help="the pre-operative airway map (airway.json, a centreline JSON, OBJ or VTK polylines; "
        "docs/airway_map.md): also localise the tip in it, as `map` on every fused state",
    )
    parser.add_argument(
        "--airway-surface",
        default=None,
        metavar="FILE",
        help="with a centreline-only --airway: the segmented surface (STL/OBJ/PLY/VTK), for the radii",
    )
    parser.add_argument(
        "--target",
        default=None,
        metavar="X,Y,Z",
        help="with --airway: a target (a nodule) in map coordinates, mm: the route and distance to it",
    )
    parser.add_argument(
        "--registration",
        default=None,
        metavar="FILE",
        help="with --airway: point pairs instead of the default start (in the trachea, looking down it), "
        'as JSON {"world": [[x,y,z], ...], "map": [[x,y,z], ...]}, at least 3 pairs',
    )
    parser.add_argument(
        "--start-view",
        default="head",
        choices=("head", "face", "unknown"),
        help="with --airway: how the scope is held at the start, which gives the roll about the trachea. "
        "head (default): the standard view from the patient's head, anterior up and the patient's right "
        "on the image's right; face: facing the patient, turned half a turn; unknown: the roll is found "
        "at the first carina (less reliable: two main bronchi that look alike can swap)",
    )
    return parser


def parse_point(text: str, flag: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{flag} {text!r}: expected X,Y,Z in mm") from None
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise ConfigError(f"{flag} {text!r}: coordinates must be finite")
    return x, y, z


def read_registration(path: str, airway):
    """``--registration FILE``: the rigid map pose of the VO's world from the user's point pairs."""
    from services.observer.map_localiser import Registration

    try:
        pairs = json.loads(Path(path).read_text())
        world, points = np.asarray(pairs["world"], dtype=float), np.asarray(pairs["map"], dtype=float)
    except FileNotFoundError:
        raise ConfigError(f"--registration {path}: file not found") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(
            f"--registration {path}: expected {{'world': [...], 'map': [...]}}: {exc}"
        ) from None
    if world.ndim != 2 or world.shape != points.shape or world.shape[1:] != (3,) or len(world) < 3:
        raise ConfigError(f"--registration {path}: needs at least 3 pairs of 3-D points, as many of each")
    try:
        return Registration.from_point_pairs(world, points)
    except ValueError as exc:
        raise ConfigError(f"--registration {path}: {exc}") from None


def build_navigator(args, airway=None):
    """A maker of the map-aided estimator from --airway and its companions; None without a map.
    ``airway``: the map already loaded from --airway (the service shares it with its displays)."""
    if args.airway is None:
        for flag in ("target", "registration", "airway_surface"):
            if getattr(args, flag) is not None:
                raise ConfigError(f"--{flag.replace('_', '-')} needs --airway")
        if args.start_view != "head":
            raise ConfigError("--start-view needs --airway")
        return None
    from services.observer.map_localiser import MapLocaliserConfig
    from services.observer.map_mode import MapNavigator

    airway = load_airway(args) if airway is None else airway
    target = None if args.target is None else parse_point(args.target, "--target")
    registration = None if args.registration is None else read_registration(args.registration, airway)
    config = MapLocaliserConfig(start_view=args.start_view)
    log.info(
        "observer: localising in the airway map %s (%d branches), start view %s",
        args.airway,
        len(airway),
        args.start_view if registration is None else "from point pairs",
    )
    return lambda: MapNavigator(airway, target, config=config, registration=registration)


def checkpoint_path(args, env: Mapping[str, str] | None = None) -> Path | None:
    if args.no_checkpoint:
        return None
    env = os.environ if env is None else env
    chosen = args.checkpoint or env.get(checkpoint.ENV)
    if chosen:
        return Path(chosen)
    keys = keyspace_from(args, env)
    return checkpoint.default_path(keys.prefix, keys.scope, zenoh_settings(args, env)["listen"])


def api_token(args, env: Mapping[str, str] | None = None) -> str | None:
    """The REST bearer token from --http-token-file, then the environment; None if none is set."""
    return read_api_token(args.http_token_file, env)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def check_exposure(host: str, token: str | None, no_auth: bool) -> None:
    """Refuse to serve REST open on an address other hosts can reach, unless told to."""
    if token or is_loopback(host):
        return
    if not no_auth:
        raise ConfigError(
            f"REST on {host} needs a bearer token: pass --http-token-file FILE (or set "
            f"{TOKEN_ENV['file']}), or --http-no-auth to serve it without one"
        )
    log.warning("REST on %s without a token (--http-no-auth): anyone who reaches it can read it", host)


def build_core(args, clock=None, airway=None) -> ObserverCore:
    """The service's pure core from its flags (the offline pipeline builds it the same way);
    ``airway`` as for :func:`build_navigator`."""
    config = ObserverConfig(
        gains=ObserverGains.preset(args.gains),
        speed_cue=args.speed_cue,
        join_timeout_s=args.join_timeout,
        stale_after_s=args.stale_after,
    )
    navigator = build_navigator(args, airway)
    if clock is None:
        return ObserverCore(config, navigator=navigator)
    return ObserverCore(config, clock=clock, navigator=navigator)


def make_run(args):
    token = None
    if not args.no_http:
        token = api_token(args)
        check_exposure(args.http_host, token, args.http_no_auth)
    airway = load_airway(args)  # once, before anything starts: the estimator and the displays share it
    core = build_core(args, airway=airway)
    config = core.config
    trajectory = TrajectoryLog()
    checkpoint_file = checkpoint_path(args)
    writer = None
    if checkpoint_file is not None:
        if not checkpoint_file.parent.is_dir():
            raise ConfigError(f"--checkpoint {checkpoint_file}: its folder does not exist")
        snapshot = checkpoint.load(checkpoint_file)
        if snapshot is not None:
            core.offer_checkpoint(snapshot)
        writer = checkpoint.CheckpointWriter(checkpoint_file)

    def run_with_servers(bus, stop):
        with contextlib.ExitStack() as servers:
            viewers = []
            if args.foxglove_port is not None:
                viewers.append(foxglove_live(args, airway))
                servers.callback(viewers[-1].close)
            if not args.no_http:
                from services.observer.api import create_app

                live = None if args.no_live else LiveFeed(airway)
                app = create_app(
                    trajectory,
                    lambda: health_report(bus, core, trajectory, writer),
                    stale_after_s=config.stale_after_s,
                    lost_after_s=config.lost_after_s,
                    token=token,
                    live=live,
                )
                if token:
                    log.info("observer REST requires a bearer token")
                servers.enter_context(RestServer(app, args.http_host, args.http_port))
                if live is not None:
                    viewers.append(live)
                    servers.callback(live.close)  # before the server stops: its clients are let go
            run(bus, core, trajectory, stop, writer, tuple(viewers))

    return run_with_servers


def load_airway(args):
    """The map of --airway (with --airway-surface); None without one."""
    if not args.airway:
        return None
    from shared.airway_map import AirwayMap

    return AirwayMap.load(args.airway, surface=args.airway_surface)


def foxglove_live(args, airway):
    """foxglove-sdk's WebSocket server on --foxglove-host:--foxglove-port, with the map if given."""
    from services.observer.foxglove_live import FoxgloveLive

    server = FoxgloveLive(args.foxglove_host, args.foxglove_port, airway)
    log.info("observer: Foxglove live on ws://%s:%d", args.foxglove_host, server.port)
    return server


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return serve("observer", args, lambda: make_run(args))


if __name__ == "__main__":
    exit_process(main())
