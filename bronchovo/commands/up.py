"""``bronchovo up``: the pipeline, each service in its own process, started by ``shared.launcher``."""

from __future__ import annotations

import threading
from pathlib import Path

from bronchovo.commands.options import WITH_DEFAULTS
from shared.errors import ConfigError
from shared.service import install_stop_handlers


def add_parser(sub) -> None:
    from shared.launcher import PIPELINE_ORDER

    p = sub.add_parser(
        "up",
        help="start the pipeline, each service in its own process",
        formatter_class=WITH_DEFAULTS,
    )
    p.add_argument(
        "--source",
        default=None,
        help="sim:SEED | images:DIR | video:FILE | camera:INDEX | mcap:FILE (when the source runs here)",
    )
    p.add_argument("--sim-duration", type=float, default=None, help="for sim: seconds of fly-through")
    p.add_argument(
        "--intrinsics", default=None, metavar="FILE", help="the camera's calibration (bronchovo calibrate)"
    )
    p.add_argument(
        "--fov",
        default=None,
        metavar="auto|none|FILE",
        help="the source's field of view (default: auto for images, video and camera)",
    )
    p.add_argument(
        "--roi", default=None, metavar="X,Y,W,H", help="the source uses only this part of the frame"
    )
    p.add_argument("--deinterlace", default=None, choices=("auto", "on", "off"), help="PAL/NTSC fields")
    p.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(PIPELINE_ORDER)}")
    p.add_argument("--record", default=None, metavar="FILE", help="also run the recorder into this MCAP")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--scope", default="default", help="scope id of this run's keys")
    p.add_argument("--prefix", default="bronchovo", help="key prefix")
    p.add_argument("--rate", default=None, help="source rate: orig, max or fps")
    p.add_argument("--max-frames", type=int, default=None, help="source stops after this many frames")
    p.add_argument("--http-port", type=int, default=8080, help="the observer's REST port (on 127.0.0.1)")
    p.add_argument(
        "--foxglove-port",
        type=int,
        default=None,
        metavar="N",
        help="the observer serves the recordings' Foxglove channels live on 127.0.0.1:N",
    )
    p.add_argument("--vo-backend", default=None, help="the VO service's feature backend: orb, sift or flow")
    p.add_argument(
        "--loops", action="store_true", help="the VO closes loops on revisits (pose-graph corrected poses)"
    )
    p.add_argument("--log-dir", default=None, help="where each child's log goes (default: a temp folder)")
    p.add_argument(
        "--no-restart", action="store_true", help="leave a crashed service down instead of restarting it"
    )
    p.add_argument(
        "--listen-host",
        default="127.0.0.1",
        help="address the children listen on; another host's address for a two-host deployment",
    )
    p.add_argument(
        "--port-base",
        type=int,
        default=None,
        help="fixed ports from here, in pipeline order, so another host can name them (default: free ports)",
    )
    p.add_argument(
        "--peer",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another host's endpoint that every child also dials, e.g. tcp/10.0.0.1:7447; repeatable",
    )
    p.add_argument("--protocol", choices=("tcp", "tls"), default="tcp", help="Zenoh link protocol")
    p.add_argument(
        "--zenoh-config-dir",
        default=None,
        metavar="DIR",
        help="each service loads DIR/<service>.json5 (the rendered configs of deploy/zenoh: mTLS, ACL)",
    )
    p.add_argument(
        "--airway",
        default=None,
        metavar="FILE|sim",
        help="the observer localises the tip in this airway map (docs/airway_map.md); `sim` takes the "
        "simulated airway of a sim:SEED source, as `sim sequence` writes it to airway.json",
    )
    p.add_argument("--target", default=None, metavar="X,Y,Z", help="with --airway: a target in map mm")
    p.add_argument(
        "--start-view",
        default=None,
        choices=("head", "face", "unknown"),
        help="with --airway: how the scope is held at the start (the observer's --start-view; default head)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the exact commands and exit")


def _port_range(base: int | None, only: tuple[str, ...] | None) -> list[int] | None:
    from shared.launcher import PIPELINE_ORDER

    if base is None:
        return None
    return list(range(base, base + len(only or PIPELINE_ORDER)))


def _airway_for_up(args) -> str | None:
    """The map file the observer gets: the user's, or for ``--airway sim`` the simulated airway of the
    ``sim:SEED`` source written where the run's logs go (what a CT of that airway would give)."""
    if args.airway != "sim":
        return args.airway
    kind, _, seed = (args.source or "").partition(":")
    if kind != "sim" or not seed.isdigit():
        raise ConfigError("--airway sim needs a --source sim:SEED (the simulated airway to map)")
    import tempfile

    from shared.airway_map import AirwayMap
    from sim.simulation import SimConfig
    from sim.tree import generate_tree

    folder = Path(args.log_dir or tempfile.mkdtemp(prefix="bronchovo-up-"))
    folder.mkdir(parents=True, exist_ok=True)
    args.log_dir = str(folder)
    path = folder / "airway.json"
    AirwayMap.from_tree(generate_tree(int(seed), SimConfig().tree)).save(path)
    return str(path)


def run(args) -> int:
    from shared import launcher

    source_args: list[str] = []
    if args.rate:
        source_args += ["--rate", args.rate]
    if args.max_frames is not None:
        source_args += ["--max-frames", str(args.max_frames)]
    if args.sim_duration is not None:
        source_args += ["--sim-duration", str(args.sim_duration)]
    for flag in ("intrinsics", "fov", "roi", "deinterlace"):  # the source's camera and frame options
        if getattr(args, flag) is not None:
            source_args += [f"--{flag}", getattr(args, flag)]
    only = tuple(s.strip() for s in args.only.split(",") if s.strip()) if args.only else None
    airway = _airway_for_up(args)
    observer_args = ["--http-port", str(args.http_port)]
    if args.foxglove_port is not None:
        observer_args += ["--foxglove-port", str(args.foxglove_port)]
    if airway:
        observer_args += ["--airway", airway]
    if args.target:
        observer_args += ["--target", args.target]
    if args.start_view:
        observer_args += ["--start-view", args.start_view]
    service_args = {"observer": tuple(observer_args)}
    if airway:
        service_args["recorder"] = ("--airway", airway)
    vo_args = ("--backend", args.vo_backend) if args.vo_backend else ()
    vo_args += ("--loops",) if args.loops else ()
    if vo_args:
        service_args["vo"] = vo_args
    commands = launcher.plan(
        args.source,
        only,
        args.record,
        scope=args.scope,
        prefix=args.prefix,
        source_args=tuple(source_args),
        service_args=service_args,
        listen_host=args.listen_host,
        peers=tuple(args.peer),
        ports=_port_range(args.port_base, only),
        protocol=args.protocol,
        zenoh_config_dir=args.zenoh_config_dir,
    )
    if args.dry_run:
        for command in commands:
            print(command.shell())
        return 0
    from bronchovo.preflight import check_up

    record_folder = {"the recording's folder": str(Path(args.record).parent)} if args.record else {}
    check_up(
        [c.name for c in commands],
        args.source,
        http_port=args.http_port,
        foxglove_port=args.foxglove_port,
        listen_host=args.listen_host,
        ports=_port_range(args.port_base, only),
        folders=record_folder,
        airway=airway,
        intrinsics=args.intrinsics,
        fov=args.fov,
        roi=args.roi,
    )
    stop = threading.Event()
    install_stop_handlers(stop)
    restart = launcher.NO_RESTART if args.no_restart else launcher.RestartPolicy()
    return launcher.run(commands, args.duration, args.log_dir, stop, restart=restart)
