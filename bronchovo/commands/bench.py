"""``bronchovo bench``: the benchmarks, one registry entry each, that print what they measured."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from bronchovo.commands.options import LOOK_HELP, WITH_DEFAULTS, add_json
from shared.camera import parse_size
from sim.seeds import parse_seeds


@dataclass(frozen=True)
class Benchmark:
    """``bronchovo bench NAME``: its help line, a function that adds its flags and one that runs it."""

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks that print what they measured")
    verbs = p.add_subparsers(dest="bench_verb", required=True)
    for bench in BENCHMARKS:
        bench.add_arguments(verbs.add_parser(bench.name, help=bench.help, formatter_class=WITH_DEFAULTS))


def run(args) -> int:
    return BY_NAME[args.bench_verb].run(args)


# --- flags that several benchmarks take -----------------------------------------------------------


def _seeds(p, default: str, help: str = "evaluation seeds") -> None:
    p.add_argument("--seeds", default=default, help=help)


def _seed(p, default: int = 0, help: str = "simulated fly-through") -> None:
    p.add_argument("--seed", type=int, default=default, help=help)


def _duration(p, default: float, help: str | None = None) -> None:
    p.add_argument("--duration", type=float, default=default, help=help)


def _size(p, default: str) -> None:
    p.add_argument("--size", default=default, help="frame size WxH")


# --- the benchmarks, in the order `bronchovo bench --help` lists them ------------------------------


def _bus_arguments(p) -> None:
    p.add_argument("--sizes", default="1000,200000,1000000", help="payload sizes in bytes")
    p.add_argument("--n", type=int, default=300, help="round trips per size for latency")
    p.add_argument("--burst", type=int, default=300, help="messages per size for throughput")
    add_json(p, "also write the figures as JSON")


def _bus(args) -> int:
    from evaluation.bench_bus import main

    return main([int(s) for s in args.sizes.split(",")], args.n, args.burst, args.json)


def _recorder_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--fps", type=float, default=30.0)
    _size(p, "640x480")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="lz4")
    add_json(p, "also write the figures as JSON")


def _recorder(args) -> int:
    from evaluation.bench_recorder import main

    width, height = parse_size(args.size)
    return main(args.seconds, args.fps, width, height, args.compression, args.json)


def _perception_arguments(p) -> None:
    p.add_argument("--sizes", default="256x256,480x480")
    p.add_argument("--frames", type=int, default=40)
    _seed(p, help="an evaluation seed")
    add_json(p)


def _perception(args) -> int:
    from evaluation.bench_perception import main

    return main([parse_size(s) for s in args.sizes.split(",")], args.frames, args.seed, args.json)


def _depth_arguments(p) -> None:
    _seeds(p, "2500-2503", "test seeds (never trained on)")
    _duration(p, 36.0)
    p.add_argument("--every", type=int, default=6)
    add_json(p)


def _depth(args) -> int:
    from evaluation.bench_accuracy_perception import bench_depth

    return bench_depth(parse_seeds(args.seeds), args.duration, args.every, args.json)


def _heading_arguments(p) -> None:
    _seeds(p, "0-2")
    _duration(p, 60.0)
    add_json(p)


def _heading(args) -> int:
    from evaluation.bench_accuracy_perception import bench_heading

    return bench_heading(parse_seeds(args.seeds), args.duration, args.json)


def _vo_arguments(p) -> None:
    _seeds(p, "0-2")
    _duration(p, 30.0)
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--look", default=None, help=f"one look for all seeds, not randomised ones: {LOOK_HELP}")
    add_json(p)


def _vo(args) -> int:
    from evaluation.bench_vo import main

    return main(parse_seeds(args.seeds), args.duration, args.fps, args.json, args.look)


def _accuracy_arguments(p) -> None:
    _seeds(p, "200-207", "evaluation seeds, one per sequence (never trained or tuned on)")
    p.add_argument(
        "--durations", default="30,45,60,90,120,150,180,300", help="seconds per sequence (one value: all)"
    )
    p.add_argument("--out", default="bench-accuracy", help="folder for the table, JSON and plots")
    add_json(p)


def _accuracy(args) -> int:
    from evaluation.bench_accuracy import main

    durations = [float(d) for d in args.durations.split(",")]
    return main(parse_seeds(args.seeds), durations, args.out, args.json)


def _ablation_arguments(p) -> None:
    _seeds(p, "100-101", "evaluation seeds (the drift preset's tuning seeds)")
    _duration(p, 60.0)
    add_json(p)


def _ablation(args) -> int:
    from evaluation.bench_ablation import main

    return main(parse_seeds(args.seeds), args.duration, args.json)


def _speed_arguments(p) -> None:
    p.add_argument("--rates", default="10,15,20,30", help="source rates to try, in order, until one fails")
    _duration(p, 20.0, "seconds of simulated video per rate")
    _size(p, "256x256")
    p.add_argument("--p95-ms", type=float, default=150.0, help="end-to-end p95 latency target")
    p.add_argument("--live-sim", action="store_true", help="render the simulator live in the source")
    p.add_argument(
        "--sim-ray-stride",
        type=int,
        default=1,
        help="with --live-sim: the source's --sim-ray-stride (2: the fast render; 1: the exact one)",
    )
    add_json(p)


def _speed(args) -> int:
    from evaluation.bench_speed import main

    rates = [float(r) for r in args.rates.split(",")]
    if args.sim_ray_stride != 1 and not args.live_sim:
        print(
            "--sim-ray-stride needs --live-sim (pre-rendered frames are read, not rendered)",
            file=sys.stderr,
        )
        return 2
    return main(rates, args.duration, args.size, args.p95_ms, args.live_sim, args.json, args.sim_ray_stride)


def _startup_arguments(p) -> None:
    p.add_argument("--runs", type=int, default=3, help="cold starts")
    _seed(p, 300)
    _size(p, "256x256")
    p.add_argument("--rate", type=float, default=10.0, help="source rate, fps")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the first pose")
    add_json(p)


def _startup(args) -> int:
    from evaluation.bench_startup import main

    return main(args.runs, args.seed, args.size, args.rate, args.timeout, args.json)


def _live_arguments(p) -> None:
    p.add_argument("--rate", type=float, default=10.0, help="camera rate, fps")
    _duration(p, 20.0, "seconds of video per run")
    p.add_argument("--slow-client-ms", type=float, default=300.0, help="the slow client's time per frame")
    add_json(p)


def _live(args) -> int:
    from evaluation.bench_live import main

    return main(args.rate, args.duration, args.slow_client_ms, args.json)


def _faults_arguments(p) -> None:
    from evaluation.fault_drill import VICTIMS

    p.add_argument("--victims", default=",".join(VICTIMS), help="services to kill, in this order")
    _seed(p)
    p.add_argument(
        "--settle",
        type=float,
        default=3.0,
        metavar="S",
        help="seconds between one victim's recovery and the next kill; above the launcher's 10 s of "
        "uptime that resets its backoff, one service can be killed any number of times",
    )
    add_json(p)


def _faults(args) -> int:
    from evaluation.fault_drill import main

    victims = tuple(v.strip() for v in args.victims.split(",") if v.strip())
    return main(victims, args.seed, args.json, args.settle)


def _two_host_arguments(p) -> None:
    _seed(p)
    add_json(p)


def _two_host(args) -> int:
    from evaluation.two_host import main

    return main(args.seed, args.json)


def _observer_arguments(p) -> None:
    p.add_argument("--png", default="observer_study.png", help="where the three panels go ('' for none)")
    p.add_argument("--tune", action="store_true", help="also re-run the grid search behind the tuned preset")
    add_json(p)


def _observer(args) -> int:
    from evaluation.bench_observer import main

    return main(args.png or None, args.tune, args.json)


def _navigation_arguments(p) -> None:
    from evaluation.bench_navigation import add_arguments

    add_arguments(p)


def _navigation(args) -> int:
    from evaluation.bench_navigation import run

    return run(args)


def _clinical_arguments(p) -> None:
    from evaluation.bench_clinical import add_arguments

    add_arguments(p)


def _clinical(args) -> int:
    from evaluation.bench_clinical import main

    return main(parse_seeds(args.seeds), args.duration, args.fps, args.json)


BENCHMARKS = (
    Benchmark("bus", "our bus layer against raw zenoh-python: latency and throughput", _bus_arguments, _bus),
    Benchmark(
        "recorder", "can the recorder keep up with 30 fps 640x480 raw frames?", _recorder_arguments, _recorder
    ),
    Benchmark(
        "perception",
        "per-frame latency and memory of detector, SORT, depth, heading",
        _perception_arguments,
        _perception,
    ),
    Benchmark(
        "depth", "depth U-Net against photometric depth on held-out test seeds", _depth_arguments, _depth
    ),
    Benchmark(
        "heading",
        "heading error to the true airway direction over fly-throughs",
        _heading_arguments,
        _heading,
    ),
    Benchmark(
        "vo",
        "VO backends' fps and ATE, and the looming cues' correlation with the true speed",
        _vo_arguments,
        _vo,
    ),
    Benchmark(
        "accuracy",
        "the paper's Table I on simulated airways: ATE/RPE of each VO backend and of ours",
        _accuracy_arguments,
        _accuracy,
    ),
    Benchmark(
        "ablation",
        "diagnosis: the fused ATE with the heading or the speed cue swapped for the truth",
        _ablation_arguments,
        _ablation,
    ),
    Benchmark(
        "speed",
        "the live pipeline, each service its own process: fps, latency per stage, CPU, memory, drops",
        _speed_arguments,
        _speed,
    ),
    Benchmark(
        "startup",
        "bronchovo up on the simulator, cold: seconds to each service's liveliness and the first pose",
        _startup_arguments,
        _startup,
    ),
    Benchmark(
        "live",
        "the live page's cost to the observer, frames and latency in a real browser, a slow client",
        _live_arguments,
        _live,
    ),
    Benchmark(
        "faults",
        "kill -9 each service in turn during a live run: detection, restart and recovery times",
        _faults_arguments,
        _faults,
    ),
    Benchmark(
        "two-host",
        "perception and cart hosts in network namespaces over a veth pair: clean, delay+loss, link down",
        _two_host_arguments,
        _two_host,
    ),
    Benchmark(
        "observer",
        "the paper's observer simulation study, the tuned variant and the update cost",
        _observer_arguments,
        _observer,
    ),
    Benchmark(
        "navigation",
        "the tip in the airway map on simulated procedures, no alignment: VO, observer, map-aided",
        _navigation_arguments,
        _navigation,
    ),
    Benchmark(
        "clinical",
        "the same fly-throughs as plain frames and in a video processor's layout (--fov auto)",
        _clinical_arguments,
        _clinical,
    ),
)
BY_NAME = {bench.name: bench for bench in BENCHMARKS}
