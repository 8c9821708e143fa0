"""``bronchovo train``: the lumen detector (two stages, pseudo-labels) or the depth network."""

from __future__ import annotations

import json
from pathlib import Path

from bronchovo.commands.options import WITH_DEFAULTS
from sim.seeds import parse_seeds


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train the lumen detector or the depth network")
    verbs = p.add_subparsers(dest="train_verb", required=True)
    det = verbs.add_parser(
        "detector", help="YOLOv8n from scratch, then pseudo-label fine-tuning", formatter_class=WITH_DEFAULTS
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
    dep = verbs.add_parser(
        "depth", help="the depth U-Net on simulator depth pairs", formatter_class=WITH_DEFAULTS
    )
    dep.add_argument("--data", required=True, help="a `sim dataset` folder (images/ and depth/)")
    dep.add_argument("--out", required=True, help="where the weights go (.pt); a .json card goes beside")
    dep.add_argument("--epochs", type=int, default=15)
    dep.add_argument("--batch", type=int, default=16)
    dep.add_argument("--threads", type=int, default=2)
    dep.add_argument("--init", default=None, metavar="WEIGHTS", help="fine-tune these weights (.pt)")
    dep.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (one-cycle)")


def run(args) -> int:
    return _train_depth(args) if args.train_verb == "depth" else _train_detector(args)


def _train_depth(args) -> int:
    from services.depth.network import DepthTrainParams, train_depth

    card = train_depth(
        args.data,
        args.out,
        DepthTrainParams(args.epochs, args.batch, args.lr, threads=args.threads, init=args.init),
    )
    print(json.dumps(card["val_metrics"], indent=2))
    return 0


def _train_detector(args) -> int:
    import shutil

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
