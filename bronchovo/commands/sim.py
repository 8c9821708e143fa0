"""``bronchovo sim``: the airway simulator's fly-throughs, datasets, previews, render speed and trees."""

from __future__ import annotations

import json

from bronchovo.commands.options import LOOK_HELP, WITH_DEFAULTS, add_json
from shared.camera import parse_size
from shared.errors import BronchovoError
from sim.seeds import parse_seeds

SIM_FPS_TARGET = 40  # issue #17: the simulator at >= 40 fps at 256x256 on one core


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="the airway simulator")
    verbs = p.add_subparsers(dest="sim_verb", required=True)
    seq = verbs.add_parser(
        "sequence",
        help="one fly-through to disk: frames, depth, truth, lumens",
        formatter_class=WITH_DEFAULTS,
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
        "dataset", help="an ultralytics-ready lumen dataset with depth pairs", formatter_class=WITH_DEFAULTS
    )
    _add_sim_options(ds, duration=40.0)
    ds.add_argument("--format", choices=("yolo",), default="yolo")
    ds.add_argument("--out", required=True, help="output folder")
    ds.add_argument("--train-seeds", default="1000-1019", help="tree seeds for training (never evaluation's)")
    ds.add_argument("--val-seeds", default="2000-2003", help="held-out tree seeds for validation")
    ds.add_argument("--every", type=int, default=5, help="keep every n-th frame")
    pv = verbs.add_parser(
        "preview", help="a contact sheet for eyeballing realism", formatter_class=WITH_DEFAULTS
    )
    _add_sim_options(pv, duration=60.0)
    pv.add_argument("--out", required=True, help="PNG to write")
    pv.add_argument("--seeds", default="0-3", help="one row per seed")
    pv.add_argument("--per-seed", type=int, default=6, help="frames per row")
    pv.add_argument("--boxes", action="store_true", help="draw the ground-truth lumen boxes")
    bench = verbs.add_parser("bench", help="render fps on one core", formatter_class=WITH_DEFAULTS)
    bench.add_argument("--sizes", default="256x256,480x480", help="comma-separated WxH")
    bench.add_argument("--frames", type=int, default=100, help="frames per size")
    bench.add_argument(
        "--ray-strides",
        default="1,2",
        help="comma-separated: 1 is the exact render, 2 the fast one (--sim-ray-stride)",
    )
    add_json(bench, "also write the figures as JSON")
    tree = verbs.add_parser(
        "tree", help="statistics of a generated airway tree", formatter_class=WITH_DEFAULTS
    )
    tree.add_argument("--seed", type=int, default=0)


def run(args) -> int:
    VERBS[args.sim_verb](args)
    return 0


def _sequence(args) -> None:
    from sim import outputs

    config = _sim_config(args)
    clinical = None
    if args.clinical or args.clinical_size:
        size = parse_size(args.clinical_size) if args.clinical_size else None
        clinical = outputs.clinical_layout(config, size)
    out = outputs.write_sequence(config, args.out, clinical=clinical)
    print(f"wrote {out}")


def _dataset(args) -> None:
    from sim import outputs

    out = outputs.write_yolo_dataset(
        args.out,
        parse_seeds(args.train_seeds),
        parse_seeds(args.val_seeds),
        _sim_config(args),
        every=args.every,
    )
    print(f"wrote {out / 'dataset.yaml'}")


def _preview(args) -> None:
    from sim import outputs

    out = outputs.write_preview(
        args.out, parse_seeds(args.seeds), args.per_seed, _sim_config(args), args.boxes, args.randomize
    )
    print(f"wrote {out}")


def _bench(args) -> None:
    from sim import outputs

    sizes = [parse_size(s) for s in args.sizes.split(",")]
    strides = tuple(int(s) for s in args.ray_strides.split(","))
    results = outputs.bench_render(sizes, args.frames, ray_strides=strides)
    print("sim bench: one core, a real fly-through's poses (seed 0)")
    for r in results:
        psnr = f", PSNR {r['psnr_db_vs_exact']:.1f} dB against stride 1" if "psnr_db_vs_exact" in r else ""
        print(
            f"  {r['width']}x{r['height']} ray stride {r['ray_stride']}: render {r['render_fps']:.1f} fps "
            f"({r['render_ms']:.1f} ms), with lumen labels {r['with_labels_fps']:.1f} fps, "
            f"{r['triangles']} triangles{psnr}"
        )
    for r in results:
        if (r["width"], r["height"]) == (256, 256):
            verdict = "met" if r["render_fps"] >= SIM_FPS_TARGET else "NOT met"
            print(
                f"target (>= {SIM_FPS_TARGET} fps at 256x256 on one core), "
                f"ray stride {r['ray_stride']}: {verdict}"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


def _tree(args) -> None:
    from sim.tree import generate_tree

    print(json.dumps(generate_tree(args.seed).stats(), indent=2))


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


# Each sub-verb's runner: it prints what it wrote or measured.
VERBS = {"sequence": _sequence, "dataset": _dataset, "preview": _preview, "bench": _bench, "tree": _tree}
