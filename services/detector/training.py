"""Training the lumen detector: the paper's two stages, from scratch, offline.

The two stages are :func:`train_two_stage`'s; :func:`offline_ultralytics` keeps ultralytics off the
network.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import TypedDict

import cv2
import numpy as np

from shared.errors import ConfigError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp"}


@dataclasses.dataclass(frozen=True)
class TrainParams:
    epochs: int = 20
    imgsz: int = 256
    batch: int = 32
    threads: int = 2
    seed: int = 0
    patience: int = 100
    # AdamW at 0.002 is what ultralytics' optimizer=auto picks for runs this short; it is named
    # explicitly because "auto" silently ignores lr0, which fine-tuning needs.
    lr0: float = 0.002
    warmup_epochs: float = 3.0


class _Finetune(TypedDict):
    lr0: float
    warmup_epochs: float


# Fine-tuning from the stage-1 weights: a quarter of the learning rate and no warm-up,
# whose high bias learning rate would first undo what stage 1 learnt.
FINETUNE: _Finetune = {"lr0": 0.0005, "warmup_epochs": 0.0}


def offline_ultralytics(threads: int) -> None:
    """Keep ultralytics off the network and to the given number of threads.

    Everything in ultralytics that would go to the network (fonts for plots, the
    AMP check's weights, hub) stays off the code path: ``plots=False``,
    ``amp=False``, a settings folder of our own, and a local architecture file.
    """
    os.environ.setdefault("YOLO_CONFIG_DIR", str(Path(tempfile.gettempdir()) / "bronchovo-ultralytics"))
    os.environ["YOLO_OFFLINE"] = "1"
    import torch

    torch.set_num_threads(threads)


def train_yolo(
    data_yaml: str | Path, out_dir: str | Path, params: TrainParams, init: str = "yolov8n.yaml"
) -> Path:
    """One ultralytics training run; returns the best weights."""
    offline_ultralytics(params.threads)
    from ultralytics import YOLO

    out_dir = Path(out_dir).resolve()
    model = YOLO(init)
    model.train(
        data=str(data_yaml),
        epochs=params.epochs,
        imgsz=params.imgsz,
        batch=params.batch,
        workers=0,
        device="cpu",
        amp=False,
        plots=False,
        project=str(out_dir.parent),
        name=out_dir.name,
        exist_ok=True,
        seed=params.seed,
        deterministic=True,
        # ultralytics drops a .pt model's weights unless told they are the pretrained ones.
        pretrained=str(init) if str(init).endswith(".pt") else False,
        optimizer="AdamW",
        lr0=params.lr0,
        warmup_epochs=params.warmup_epochs,
        patience=params.patience,
        verbose=True,
        # The simulator already randomises appearance; keep geometric augmentation
        # modest so lumen boxes stay tight, and no mosaic-of-four on 256 px frames.
        mosaic=0.5,
        degrees=10.0,
        fliplr=0.5,
        flipud=0.0,
        hsv_h=0.02,
        hsv_s=0.5,
        hsv_v=0.4,
    )
    best = out_dir / "weights" / "best.pt"
    if not best.exists():
        raise ConfigError(f"training produced no weights in {out_dir}")
    return best


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"image folder not found: {folder}")
    images = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise ConfigError(f"no images in {folder}")
    return images


def pseudo_label(
    weights: str | Path, images: list[Path], out_dir: str | Path, conf: float, imgsz: int = 256
) -> tuple[int, int]:
    """Write YOLO labels predicted above ``conf`` next to copies of the images; (images, boxes)."""
    offline_ultralytics(int(os.environ.get("BRONCHOVO_THREADS", "2")))
    from ultralytics import YOLO

    model = YOLO(str(weights))
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "labels").mkdir(parents=True, exist_ok=True)
    n_boxes = 0
    for i, path in enumerate(images):
        image = cv2.imread(str(path))
        if image is None:
            log.warning("skipping unreadable %s", path)
            continue
        h, w = image.shape[:2]
        # ultralytics annotates predict() for every mode (stream=True: an iterator; raw tensors) and
        # Boxes.xyxy as a tensor or an array: here it is a list of Results, whose boxes are tensors.
        result = model.predict(image, imgsz=imgsz, conf=conf, verbose=False, device="cpu")[0]  # type: ignore[index]
        boxes = result.boxes.xyxy.cpu().numpy() if result.boxes is not None else np.zeros((0, 4))  # type: ignore[union-attr]
        name = f"u{i:06d}"
        cv2.imwrite(str(out_dir / "images" / f"{name}.png"), image)
        rows = [
            f"0 {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} {(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f}"
            for x1, y1, x2, y2 in boxes
        ]
        (out_dir / "labels" / f"{name}.txt").write_text("\n".join(rows) + ("\n" if rows else ""))
        n_boxes += len(rows)
    return len(images), n_boxes


def mixture_yaml(
    labelled_train: list[Path], pseudo_images: Path, val: list[Path], label_weight: int, out_dir: Path
) -> Path:
    """A dataset YAML listing each labelled image ``label_weight`` times, then the pseudo-labelled ones."""
    out_dir.mkdir(parents=True, exist_ok=True)
    labelled = [str(p.resolve()) for p in labelled_train]
    pseudo = [str(p.resolve()) for p in sorted(pseudo_images.glob("*.png"))]
    (out_dir / "train.txt").write_text("\n".join(labelled * label_weight + pseudo) + "\n")
    (out_dir / "val.txt").write_text("\n".join(str(p.resolve()) for p in val) + "\n")
    yaml = out_dir / "mixture.yaml"
    yaml.write_text(f"path: {out_dir.resolve()}\ntrain: train.txt\nval: val.txt\nnames:\n  0: lumen\n")
    return yaml


def export_onnx(weights: str | Path, out: str | Path, imgsz: int = 256) -> Path:
    """The checkpoint as a static-shape ONNX (opset 17) at ``out``.

    ultralytics writes its export beside the checkpoint, where it would replace an ONNX of the
    same name (the shipped one, for the shipped weights): it exports a copy in a folder of its own.
    """
    offline_ultralytics(2)
    from ultralytics import YOLO

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / Path(weights).name
        shutil.copy(weights, copy)
        exported = YOLO(str(copy)).export(
            format="onnx", imgsz=imgsz, dynamic=False, simplify=False, opset=17, device="cpu"
        )
        shutil.move(str(exported), out)
    return out


@dataclasses.dataclass(frozen=True)
class TwoStageResult:
    stage1: Path
    final: Path
    pseudo_images: int = 0
    pseudo_boxes: int = 0


def dataset_split_images(data_yaml: str | Path, split: str) -> list[Path]:
    """The image files an ultralytics dataset YAML names for a split (folders or lists of folders)."""
    import yaml

    data_yaml = Path(data_yaml)
    spec = yaml.safe_load(data_yaml.read_text())
    root = Path(spec.get("path", data_yaml.parent))
    entries = spec[split] if isinstance(spec[split], list) else [spec[split]]
    images: list[Path] = []
    for entry in entries:
        path = Path(entry) if Path(entry).is_absolute() else root / entry
        images += list_images(path)
    return images


def train_two_stage(
    data_yaml: str | Path,
    runs: str | Path,
    params: TrainParams,
    unlabelled_dir: str | Path | None,
    pseudo_conf: float,
    finetune_epochs: int,
    label_weight: int,
    stage1: str | Path | None = None,
    init: str | Path | None = None,
) -> TwoStageResult:
    """Stage 1 on labels (or given stage-1 weights); stage 2, when an unlabelled folder is given,
    on labels plus pseudo-labels. With ``init``, stage 1 fine-tunes those weights (the fine-tune's
    learning rate, no warm-up) instead of training from scratch.

    1. Supervised: YOLOv8n from its architecture file (no COCO weights can be
       fetched here) on labelled simulator frames.
    2. Semi-supervised bootstrapping: the stage-1 model labels unlabelled frames
       (simulator frames whose labels are withheld, or a user's own real frames)
       above a confidence threshold, and the model is fine-tuned on a weighted
       mixture of real labels and pseudo-labels (the labelled images listed
       ``label_weight`` times as often).
    """
    runs = Path(runs)
    if unlabelled_dir is not None and not Path(unlabelled_dir).is_dir():
        raise ConfigError(f"unlabelled folder not found: {unlabelled_dir}")
    if init is not None and not Path(init).is_file():
        raise ConfigError(f"weights to fine-tune not found: {init}")
    if stage1 is None and init is not None:
        stage1 = train_yolo(
            data_yaml, runs / "stage1", dataclasses.replace(params, **FINETUNE), init=str(init)
        )
    elif stage1 is None:
        stage1 = train_yolo(data_yaml, runs / "stage1", params)
    elif not Path(stage1).is_file():
        raise ConfigError(f"stage-1 weights not found: {stage1}")
    stage1 = Path(stage1)
    if unlabelled_dir is None:
        return TwoStageResult(stage1, stage1)
    unlabelled = list_images(unlabelled_dir)  # listed now: the folder may be filled while stage 1 runs
    n_images, n_boxes = pseudo_label(stage1, unlabelled, runs / "pseudo", pseudo_conf, params.imgsz)
    log.info("pseudo-labelled %d images with %d boxes above confidence %.2f", n_images, n_boxes, pseudo_conf)
    mixture = mixture_yaml(
        dataset_split_images(data_yaml, "train"),
        runs / "pseudo" / "images",
        dataset_split_images(data_yaml, "val"),
        label_weight,
        runs / "mixture",
    )
    finetune = dataclasses.replace(params, epochs=finetune_epochs, **FINETUNE)
    stage2 = train_yolo(mixture, runs / "stage2", finetune, init=str(stage1))
    return TwoStageResult(stage1, stage2, n_images, n_boxes)


def validate(weights: str | Path, data_yaml: str | Path, imgsz: int = 256) -> dict[str, float]:
    """mAP@0.5, mAP@0.5:0.95, precision and recall on the dataset's val split (held-out trees)."""
    offline_ultralytics(int(os.environ.get("BRONCHOVO_THREADS", "2")))
    from ultralytics import YOLO

    metrics = YOLO(str(weights)).val(
        data=str(data_yaml), imgsz=imgsz, split="val", device="cpu", plots=False, verbose=False, workers=0
    )
    box = metrics.box
    return {
        "map50": float(box.map50),
        "map50_95": float(box.map),
        "precision": float(box.mp),
        "recall": float(box.mr),
    }
