"""The ``bronchovo`` console script. Each verb parses its flags here and calls into the packages."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from pathlib import Path

from bronchovo import calibrate, export
from shared.camera import parse_size
from shared.errors import EXIT_CONFIG, BronchovoError, ConfigError
from shared.service import install_stop_handlers, setup_logging
from sim.seeds import parse_seeds

# The simulator's appearance presets (sim.render.LOOKS; not imported here, to keep the CLI light).
LOOK_HELP = "default, or phantom (a smooth silicone phantom with wet specular highlights)"

log = logging.getLogger("bronchovo")


def _add_up(sub) -> None:
    from shared.launcher import PIPELINE_ORDER

    p = sub.add_parser(
        "up",
        help="start the pipeline, each service in its own process",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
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


def _cmd_up(args) -> int:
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


def _add_record(sub) -> None:
    p = sub.add_parser("record", help="inspect recordings")
    verbs = p.add_subparsers(dest="record_verb", required=True)
    info = verbs.add_parser("info", help="channels, message counts, time span and rates of an MCAP file")
    info.add_argument("file")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _cmd_record(args) -> int:
    from services.recorder.info import format_info, recording_info

    info = recording_info(args.file)
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def _add_bench(sub) -> None:
    from evaluation.fault_drill import VICTIMS

    p = sub.add_parser("bench", help="benchmarks that print what they measured")
    verbs = p.add_subparsers(dest="bench_verb", required=True)
    bus = verbs.add_parser(
        "bus",
        help="our bus layer against raw zenoh-python: latency and throughput",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    bus.add_argument("--sizes", default="1000,200000,1000000", help="payload sizes in bytes")
    bus.add_argument("--n", type=int, default=300, help="round trips per size for latency")
    bus.add_argument("--burst", type=int, default=300, help="messages per size for throughput")
    bus.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    rec = verbs.add_parser(
        "recorder",
        help="can the recorder keep up with 30 fps 640x480 raw frames?",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    rec.add_argument("--seconds", type=float, default=10.0)
    rec.add_argument("--fps", type=float, default=30.0)
    rec.add_argument("--size", default="640x480", help="frame size WxH")
    rec.add_argument("--compression", choices=("zstd", "lz4", "none"), default="lz4")
    rec.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    per = verbs.add_parser(
        "perception",
        help="per-frame latency and memory of detector, SORT, depth, heading",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    per.add_argument("--sizes", default="256x256,480x480")
    per.add_argument("--frames", type=int, default=40)
    per.add_argument("--seed", type=int, default=0, help="an evaluation seed")
    per.add_argument("--json", default=None, metavar="FILE")
    dep = verbs.add_parser(
        "depth",
        help="depth U-Net against photometric depth on held-out test seeds",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    dep.add_argument("--seeds", default="2500-2503", help="test seeds (never trained on)")
    dep.add_argument("--duration", type=float, default=36.0)
    dep.add_argument("--every", type=int, default=6)
    dep.add_argument("--json", default=None, metavar="FILE")
    hd = verbs.add_parser(
        "heading",
        help="heading error to the true airway direction over fly-throughs",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    hd.add_argument("--seeds", default="0-2", help="evaluation seeds")
    hd.add_argument("--duration", type=float, default=60.0)
    hd.add_argument("--json", default=None, metavar="FILE")
    vo = verbs.add_parser(
        "vo",
        help="VO backends' fps and ATE, and the looming cues' correlation with the true speed",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    vo.add_argument("--seeds", default="0-2", help="evaluation seeds")
    vo.add_argument("--duration", type=float, default=30.0)
    vo.add_argument("--fps", type=float, default=10.0)
    vo.add_argument("--look", default=None, help=f"one look for all seeds, not randomised ones: {LOOK_HELP}")
    vo.add_argument("--json", default=None, metavar="FILE")
    acc = verbs.add_parser(
        "accuracy",
        help="the paper's Table I on simulated airways: ATE/RPE of each VO backend and of ours",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    acc.add_argument(
        "--seeds", default="200-207", help="evaluation seeds, one per sequence (never trained or tuned on)"
    )
    acc.add_argument(
        "--durations", default="30,45,60,90,120,150,180,300", help="seconds per sequence (one value: all)"
    )
    acc.add_argument("--out", default="bench-accuracy", help="folder for the table, JSON and plots")
    acc.add_argument("--json", default=None, metavar="FILE")
    ab = verbs.add_parser(
        "ablation",
        help="diagnosis: the fused ATE with the heading or the speed cue swapped for the truth",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ab.add_argument("--seeds", default="100-101", help="evaluation seeds (the drift preset's tuning seeds)")
    ab.add_argument("--duration", type=float, default=60.0)
    ab.add_argument("--json", default=None, metavar="FILE")
    sp = verbs.add_parser(
        "speed",
        help="the live pipeline, each service its own process: fps, latency per stage, CPU, memory, drops",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sp.add_argument("--rates", default="10,15,20,30", help="source rates to try, in order, until one fails")
    sp.add_argument("--duration", type=float, default=20.0, help="seconds of simulated video per rate")
    sp.add_argument("--size", default="256x256", help="frame size WxH")
    sp.add_argument("--p95-ms", type=float, default=150.0, help="end-to-end p95 latency target")
    sp.add_argument("--live-sim", action="store_true", help="render the simulator live in the source")
    sp.add_argument("--json", default=None, metavar="FILE")
    su = verbs.add_parser(
        "startup",
        help="bronchovo up on the simulator, cold: seconds to each service's liveliness and the first pose",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    su.add_argument("--runs", type=int, default=3, help="cold starts")
    su.add_argument("--seed", type=int, default=300, help="simulated fly-through")
    su.add_argument("--size", default="256x256", help="frame size WxH")
    su.add_argument("--rate", type=float, default=10.0, help="source rate, fps")
    su.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the first pose")
    su.add_argument("--json", default=None, metavar="FILE")
    lv = verbs.add_parser(
        "live",
        help="the live page's cost to the observer, frames and latency in a real browser, a slow client",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    lv.add_argument("--rate", type=float, default=10.0, help="camera rate, fps")
    lv.add_argument("--duration", type=float, default=20.0, help="seconds of video per run")
    lv.add_argument("--slow-client-ms", type=float, default=300.0, help="the slow client's time per frame")
    lv.add_argument("--json", default=None, metavar="FILE")
    fd = verbs.add_parser(
        "faults",
        help="kill -9 each service in turn during a live run: detection, restart and recovery times",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    fd.add_argument("--victims", default=",".join(VICTIMS), help="services to kill, in this order")
    fd.add_argument("--seed", type=int, default=0, help="simulated fly-through")
    fd.add_argument(
        "--settle",
        type=float,
        default=3.0,
        metavar="S",
        help="seconds between one victim's recovery and the next kill; above the launcher's 10 s of "
        "uptime that resets its backoff, one service can be killed any number of times",
    )
    fd.add_argument("--json", default=None, metavar="FILE")
    th = verbs.add_parser(
        "two-host",
        help="perception and cart hosts in network namespaces over a veth pair: clean, delay+loss, link down",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    th.add_argument("--seed", type=int, default=0, help="simulated fly-through")
    th.add_argument("--json", default=None, metavar="FILE")
    ob = verbs.add_parser(
        "observer",
        help="the paper's observer simulation study, the tuned variant and the update cost",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ob.add_argument("--png", default="observer_study.png", help="where the three panels go ('' for none)")
    ob.add_argument("--tune", action="store_true", help="also re-run the grid search behind the tuned preset")
    ob.add_argument("--json", default=None, metavar="FILE")
    from evaluation.bench_navigation import add_arguments as navigation_arguments

    nav = verbs.add_parser(
        "navigation",
        help="the tip in the airway map on simulated procedures, no alignment: VO, observer, map-aided",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    navigation_arguments(nav)
    from evaluation.bench_clinical import add_arguments as clinical_arguments

    clin = verbs.add_parser(
        "clinical",
        help="the same fly-throughs as plain frames and in a video processor's layout (--fov auto)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    clinical_arguments(clin)


def _cmd_bench(args) -> int:
    if args.bench_verb == "perception":
        from evaluation.bench_perception import main as bench

        return bench([parse_size(s) for s in args.sizes.split(",")], args.frames, args.seed, args.json)
    if args.bench_verb == "depth":
        from evaluation.bench_accuracy_perception import bench_depth

        return bench_depth(parse_seeds(args.seeds), args.duration, args.every, args.json)
    if args.bench_verb == "heading":
        from evaluation.bench_accuracy_perception import bench_heading

        return bench_heading(parse_seeds(args.seeds), args.duration, args.json)
    if args.bench_verb == "vo":
        from evaluation.bench_vo import main as bench

        return bench(parse_seeds(args.seeds), args.duration, args.fps, args.json, args.look)
    if args.bench_verb == "accuracy":
        from evaluation.bench_accuracy import main as bench

        durations = [float(d) for d in args.durations.split(",")]
        return bench(parse_seeds(args.seeds), durations, args.out, args.json)
    if args.bench_verb == "ablation":
        from evaluation.bench_ablation import main as bench

        return bench(parse_seeds(args.seeds), args.duration, args.json)
    if args.bench_verb == "speed":
        from evaluation.bench_speed import main as bench

        rates = [float(r) for r in args.rates.split(",")]
        return bench(rates, args.duration, args.size, args.p95_ms, args.live_sim, args.json)
    if args.bench_verb == "startup":
        from evaluation.bench_startup import main as bench

        return bench(args.runs, args.seed, args.size, args.rate, args.timeout, args.json)
    if args.bench_verb == "live":
        from evaluation.bench_live import main as bench

        return bench(args.rate, args.duration, args.slow_client_ms, args.json)
    if args.bench_verb == "faults":
        from evaluation.fault_drill import main as bench

        victims = tuple(v.strip() for v in args.victims.split(",") if v.strip())
        return bench(victims, args.seed, args.json, args.settle)
    if args.bench_verb == "two-host":
        from evaluation.two_host import main as bench

        return bench(args.seed, args.json)
    if args.bench_verb == "clinical":
        from evaluation.bench_clinical import main as bench

        return bench(parse_seeds(args.seeds), args.duration, args.fps, args.json)
    if args.bench_verb == "navigation":
        from evaluation.bench_navigation import run as bench

        return bench(args)
    if args.bench_verb == "observer":
        from evaluation.bench_observer import main as bench

        return bench(args.png or None, args.tune, args.json)
    if args.bench_verb == "bus":
        from evaluation.bench_bus import main as bench

        return bench([int(s) for s in args.sizes.split(",")], args.n, args.burst, args.json)
    from evaluation.bench_recorder import main as bench

    width, height = parse_size(args.size)
    return bench(args.seconds, args.fps, width, height, args.compression, args.json)


def _add_sim_options(p, duration: float = 30.0) -> None:
    p.add_argument("--seed", type=int, default=0, help="airway tree and fly-through seed")
    p.add_argument("--duration", type=float, default=duration, help="seconds of fly-through")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate (the paper evaluates at 10)")
    p.add_argument("--size", default="256x256", help="image size WxH")
    p.add_argument("--fx-per-width", type=float, default=None, help="focal length / width (default 0.9375)")
    p.add_argument("--distortion", default="", help="OpenCV k1,k2,p1,p2[,k3] radial-tangential distortion")
    p.add_argument("--generations", type=int, default=7, help="tree generations, the trachea being 0")
    p.add_argument("--mesh", default=None, help="an external airway surface (STL/OBJ/PLY/OFF/VTK)")
    p.add_argument("--centreline", default=None, help="its centreline JSON (needed for a fly-through)")
    p.add_argument("--randomize", action="store_true", help="domain-randomised appearance from the seed")
    p.add_argument("--look", default="default", help=f"appearance, without --randomize: {LOOK_HELP}")
    p.add_argument(
        "--artefacts",
        action="store_true",
        help="with --randomize: real-video artefacts too (soft focus, smear, colour cast, specular "
        "flecks, bubbles, mucus, fluid, noise, compression)",
    )
    p.add_argument("--breathing-mm", type=float, default=0.0, help="peak distal breathing displacement")
    p.add_argument("--breathing-period", type=float, default=4.0, help="seconds per breath")
    p.add_argument("--em-jitter-mm", type=float, default=0.0, help="EM-tracker jitter for em.tum")
    p.add_argument("--em-dropout", type=float, default=0.0, help="fraction of EM samples dropped")


def _sim_config(args):
    from shared.camera import DEFAULT_FX_PER_WIDTH
    from sim.simulation import SimConfig
    from sim.tree import TreeParams

    if not 1 <= args.generations <= 10:
        raise BronchovoError(f"--generations {args.generations}: use 1 to 10")
    width, height = parse_size(args.size)
    try:
        distortion = tuple(float(v) for v in args.distortion.split(",") if v.strip())
    except ValueError:
        raise BronchovoError(f"--distortion {args.distortion!r}: expected comma-separated numbers") from None
    if args.duration <= 0 or args.fps <= 0:
        raise BronchovoError("--duration and --fps must be positive")
    if args.randomize and args.look != "default":
        raise BronchovoError(f"--look {args.look} and --randomize: choose one appearance")
    return SimConfig(
        seed=args.seed,
        duration_s=args.duration,
        fps=args.fps,
        width=width,
        height=height,
        fx_per_width=args.fx_per_width or DEFAULT_FX_PER_WIDTH,
        distortion=distortion,
        mesh_path=args.mesh,
        centreline_path=args.centreline,
        randomize=args.randomize,
        look=args.look,
        artefacts=args.artefacts,
        breathing_mm=args.breathing_mm,
        breathing_period_s=args.breathing_period,
        em_jitter_mm=args.em_jitter_mm,
        em_dropout=args.em_dropout,
        tree=TreeParams(generations=args.generations),
    )


def _add_sim(sub) -> None:
    p = sub.add_parser("sim", help="the airway simulator")
    verbs = p.add_subparsers(dest="sim_verb", required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter
    seq = verbs.add_parser(
        "sequence", help="one fly-through to disk: frames, depth, truth, lumens", formatter_class=fmt
    )
    _add_sim_options(seq)
    seq.add_argument("--out", required=True, help="output folder")
    seq.add_argument(
        "--clinical",
        action="store_true",
        help="frames as a video processor shows them (field of view on black, burnt-in text, "
        "maybe interlaced), the layout drawn from the seed; depth, boxes and intrinsics follow",
    )
    seq.add_argument(
        "--clinical-size", default=None, metavar="WxH", help="its frame size (implies --clinical)"
    )
    ds = verbs.add_parser(
        "dataset", help="an ultralytics-ready lumen dataset with depth pairs", formatter_class=fmt
    )
    _add_sim_options(ds, duration=40.0)
    ds.add_argument("--format", choices=("yolo",), default="yolo")
    ds.add_argument("--out", required=True, help="output folder")
    ds.add_argument("--train-seeds", default="1000-1019", help="tree seeds for training (never evaluation's)")
    ds.add_argument("--val-seeds", default="2000-2003", help="held-out tree seeds for validation")
    ds.add_argument("--every", type=int, default=5, help="keep every n-th frame")
    pv = verbs.add_parser("preview", help="a contact sheet for eyeballing realism", formatter_class=fmt)
    _add_sim_options(pv, duration=60.0)
    pv.add_argument("--out", required=True, help="PNG to write")
    pv.add_argument("--seeds", default="0-3", help="one row per seed")
    pv.add_argument("--per-seed", type=int, default=6, help="frames per row")
    pv.add_argument("--boxes", action="store_true", help="draw the ground-truth lumen boxes")
    bench = verbs.add_parser("bench", help="render fps on one core", formatter_class=fmt)
    bench.add_argument("--sizes", default="256x256,480x480", help="comma-separated WxH")
    bench.add_argument("--frames", type=int, default=100, help="frames per size")
    bench.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    tree = verbs.add_parser("tree", help="statistics of a generated airway tree", formatter_class=fmt)
    tree.add_argument("--seed", type=int, default=0)


def _cmd_sim(args) -> int:
    from sim import outputs

    if args.sim_verb == "sequence":
        config = _sim_config(args)
        clinical = None
        if args.clinical or args.clinical_size:
            size = parse_size(args.clinical_size) if args.clinical_size else None
            clinical = outputs.clinical_layout(config, size)
        out = outputs.write_sequence(config, args.out, clinical=clinical)
        print(f"wrote {out}")
    elif args.sim_verb == "dataset":
        out = outputs.write_yolo_dataset(
            args.out,
            parse_seeds(args.train_seeds),
            parse_seeds(args.val_seeds),
            _sim_config(args),
            every=args.every,
        )
        print(f"wrote {out / 'dataset.yaml'}")
    elif args.sim_verb == "preview":
        out = outputs.write_preview(
            args.out, parse_seeds(args.seeds), args.per_seed, _sim_config(args), args.boxes, args.randomize
        )
        print(f"wrote {out}")
    elif args.sim_verb == "bench":
        sizes = [parse_size(s) for s in args.sizes.split(",")]
        results = outputs.bench_render(sizes, args.frames)
        print("sim bench: one core, a real fly-through's poses (seed 0)")
        for r in results:
            print(
                f"  {r['width']}x{r['height']}: render {r['render_fps']:.1f} fps ({r['render_ms']:.1f} ms), "
                f"with lumen labels {r['with_labels_fps']:.1f} fps, {r['triangles']} triangles"
            )
        target = next((r for r in results if (r["width"], r["height"]) == (256, 256)), None)
        if target:
            verdict = "met" if target["render_fps"] >= 20 else "NOT met"
            print(f"target (>= 20 fps at 256x256 on one core): {verdict}")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=2)
    else:
        from sim.tree import generate_tree

        print(json.dumps(generate_tree(args.seed).stats(), indent=2))
    return 0


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train the lumen detector or the depth network")
    verbs = p.add_subparsers(dest="train_verb", required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter
    det = verbs.add_parser(
        "detector", help="YOLOv8n from scratch, then pseudo-label fine-tuning", formatter_class=fmt
    )
    det.add_argument(
        "--data",
        default=None,
        help="an ultralytics dataset YAML (e.g. from `sim dataset`); without it, frames are rendered",
    )
    det.add_argument("--render-seeds", default="1000-1029", help="without --data: training trees to render")
    det.add_argument("--render-val-seeds", default="2000-2003", help="without --data: validation trees")
    det.add_argument(
        "--render-unlabelled-seeds",
        default="3000-3009",
        help="without --unlabelled: trees whose frames are rendered with labels withheld",
    )
    det.add_argument("--out", required=True, help="where the final weights go (.pt)")
    det.add_argument("--runs", default="runs/detector", help="training runs folder")
    det.add_argument("--epochs", type=int, default=16)
    det.add_argument("--imgsz", type=int, default=256)
    det.add_argument("--batch", type=int, default=32)
    det.add_argument("--threads", type=int, default=2, help="torch threads")
    det.add_argument(
        "--unlabelled", default=None, help="a folder of unlabelled frames (sim or your own real ones)"
    )
    det.add_argument(
        "--pseudo-conf", type=float, default=0.25, help="keep pseudo-labels above this confidence"
    )
    det.add_argument(
        "--stage1", default=None, help="start from these stage-1 weights instead of training them"
    )
    det.add_argument(
        "--init",
        default=None,
        metavar="WEIGHTS",
        help="fine-tune these weights (.pt) instead of from scratch",
    )
    det.add_argument("--finetune-epochs", type=int, default=4)
    det.add_argument("--label-weight", type=int, default=2, help="labelled images count this many times")
    dep = verbs.add_parser("depth", help="the depth U-Net on simulator depth pairs", formatter_class=fmt)
    dep.add_argument("--data", required=True, help="a `sim dataset` folder (images/ and depth/)")
    dep.add_argument("--out", required=True, help="where the weights go (.pt); a .json card goes beside")
    dep.add_argument("--epochs", type=int, default=15)
    dep.add_argument("--batch", type=int, default=16)
    dep.add_argument("--threads", type=int, default=2)
    dep.add_argument("--init", default=None, metavar="WEIGHTS", help="fine-tune these weights (.pt)")
    dep.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (one-cycle)")


def _cmd_train(args) -> int:
    import shutil

    if args.train_verb == "depth":
        from services.depth.network import DepthTrainParams, train_depth

        card = train_depth(
            args.data,
            args.out,
            DepthTrainParams(args.epochs, args.batch, args.lr, threads=args.threads, init=args.init),
        )
        print(json.dumps(card["val_metrics"], indent=2))
        return 0
    from services.detector.training import TrainParams, train_two_stage, validate
    from sim import seeds
    from sim.outputs import write_yolo_dataset
    from sim.simulation import SimConfig

    if args.data is None:
        train_seeds, val_seeds = parse_seeds(args.render_seeds), parse_seeds(args.render_val_seeds)
        seeds.check_disjoint(train_seeds, list(seeds.EVALUATION) + list(seeds.TEST) + val_seeds)
        base = SimConfig(duration_s=36.0, width=args.imgsz, height=args.imgsz)
        labelled = write_yolo_dataset(Path(args.runs) / "labelled", train_seeds, val_seeds, base, every=6)
        args.data = str(labelled / "dataset.yaml")
        if args.unlabelled is None and args.render_unlabelled_seeds:
            unlabelled = write_yolo_dataset(
                Path(args.runs) / "unlabelled", parse_seeds(args.render_unlabelled_seeds), [], base, every=6
            )
            args.unlabelled = str(unlabelled / "images" / "train")  # their labels are never read
    params = TrainParams(args.epochs, args.imgsz, args.batch, args.threads)
    result = train_two_stage(
        args.data,
        args.runs,
        params,
        args.unlabelled,
        args.pseudo_conf,
        args.finetune_epochs,
        args.label_weight,
        args.stage1,
        args.init,
    )
    metrics = {"stage1": validate(result.stage1, args.data, args.imgsz)}
    chosen = "stage1"
    if result.final != result.stage1:
        metrics["stage2"] = validate(result.final, args.data, args.imgsz)
        # The pseudo-label stage is kept only if it helps on the validation trees.
        if metrics["stage2"]["map50_95"] >= metrics["stage1"]["map50_95"]:
            chosen = "stage2"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(result.stage1 if chosen == "stage1" else result.final, args.out)
    card = {
        "data": str(args.data),
        "params": vars(args),
        "pseudo_images": result.pseudo_images,
        "pseudo_boxes": result.pseudo_boxes,
        "val_metrics": metrics,
        "shipped": chosen,
    }
    Path(args.out).with_suffix(".json").write_text(json.dumps(card, indent=2, default=str))
    print(json.dumps(metrics, indent=2), f"\nshipped: {chosen}")
    return 0


def _cmd_demo(args) -> int:

    from bronchovo.demo import run_demo

    stop = threading.Event()
    install_stop_handlers(stop)
    return run_demo(Path(args.out), args.seed, args.duration, stop)


def _add_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="re-run perception, VO and the observer on a recording's frames into a new recording",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("file", help="an MCAP recording with frames")
    p.add_argument("--out", required=True, help="the new recording")
    p.add_argument("--vo-backend", default=None, help="orb, sift or flow (default: the VO service's)")
    p.add_argument("--gains", default=None, help="observer gain preset (default: the observer service's)")
    p.add_argument("--speed-cue", default=None, help="observer speed cue (default: the observer service's)")


def _cmd_replay(args) -> int:
    from evaluation.offline import PipelineFlags
    from evaluation.replay import replay

    vo = ("--backend", args.vo_backend) if args.vo_backend else ()
    observer = (("--gains", args.gains) if args.gains else ()) + (
        ("--speed-cue", args.speed_cue) if args.speed_cue else ()
    )
    counts = replay(args.file, args.out, PipelineFlags(vo=vo, observer=observer))
    print(f"replayed {counts.get('frame', 0)} frames of {args.file} into {args.out}: {counts}")
    return 0


def _add_eval(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="ATE (after Sim(3)) and RPE of an estimate against a reference: TUM files or an MCAP recording",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--est", default=None, metavar="TUM", help="estimated trajectory (TUM file)")
    p.add_argument("--ref", default=None, metavar="TUM", help="reference trajectory (TUM file)")
    p.add_argument(
        "--mcap", default=None, metavar="FILE", help="a recording: estimate and truth from its streams"
    )
    p.add_argument("--estimate", choices=("state", "vo"), default="state", help="with --mcap: which stream")
    p.add_argument("--max-diff", type=float, default=0.02, metavar="S", help="TUM association tolerance")
    p.add_argument("--delta", type=int, default=10, help="RPE delta in frames")
    p.add_argument("--delta-s", type=float, default=None, metavar="S", help="RPE delta in seconds instead")
    p.add_argument("--json", default=None, metavar="FILE", help="write every figure as JSON")
    p.add_argument("--plot", default=None, metavar="PNG", help="trajectory views and error over time")


def _cmd_eval(args) -> int:
    from evaluation.trajectory_eval import main as evaluate

    return evaluate(args)


def _add_health(sub) -> None:
    from bronchovo.health import add_arguments

    p = sub.add_parser(
        "health",
        help="exit 0 when the named services are alive on the bus (and --rest URL answers 200)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_arguments(p)


def _cmd_health(args) -> int:
    from bronchovo.health import check

    return check(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bronchovo", description="vision-only bronchoscope navigation")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="verb", required=True)
    demo = sub.add_parser(
        "demo",
        help="the main job on the built-in simulator, no setup",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    demo.add_argument("--out", default="bronchovo-demo", help="folder for the recording, logs and pictures")
    demo.add_argument("--seed", type=int, default=0, help="simulated airway and fly-through")
    demo.add_argument("--duration", type=float, default=60.0, help="seconds of simulated bronchoscopy")
    _add_up(sub)
    _add_record(sub)
    _add_bench(sub)
    _add_sim(sub)
    _add_train(sub)
    _add_eval(sub)
    _add_replay(sub)
    _add_health(sub)
    calibrate.add_parser(sub)
    export.add_parser(sub)
    return parser


COMMANDS = {
    "demo": _cmd_demo,
    "up": _cmd_up,
    "record": _cmd_record,
    "bench": _cmd_bench,
    "sim": _cmd_sim,
    "train": _cmd_train,
    "eval": _cmd_eval,
    "replay": _cmd_replay,
    "health": _cmd_health,
    "calibrate": calibrate.run,
    "export": export.run,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    command = COMMANDS[args.verb]
    try:
        return command(args)
    except ConfigError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    except BronchovoError as exc:
        log.error("%s", exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
