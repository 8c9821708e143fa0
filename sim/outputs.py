"""Writing simulations to disk: sequences, training datasets, contact sheets; and the render benchmark."""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from shared.airway_map import AirwayMap
from shared.depth_png import DEPTH_PNG_SCALE_MM, depth_to_png
from shared.errors import ConfigError
from shared.trajectory import Trajectory, write_tum
from sim.clinical import ClinicalLayout
from sim.lumens import LumenBox
from sim.simulation import SimConfig, SimFrame, Simulation

log = logging.getLogger(__name__)

CLINICAL_STREAM = 13  # the clinical layout's own random stream of a seed, apart from tree and fly-through


def _prepare(out: str | Path) -> Path:
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output folder {out}: {exc}") from None
    return out


def config_json(config: SimConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def airway_map(sim: Simulation) -> AirwayMap:
    """The pre-operative map of a simulation's airway: what a CT would give, geometry and labels only.

    From the procedural tree (ids and lobes as the tree has them), or, with an
    external surface, from its centreline file with radii measured on that
    surface; the surface goes with it either way. Nothing comes from the
    fly-through or the per-frame labels. Its frame is the simulator's world
    frame: the airway is static, and breathing moves the truth (groundtruth.tum),
    not the map.
    """
    surface = (sim.mesh.vertices, sim.mesh.faces)
    if sim.config.mesh_path:
        return AirwayMap.load(sim.config.centreline_path, surface=surface)
    return AirwayMap.from_tree(sim.tree, surface=surface)


def clinical_layout(config: SimConfig, frame_size: tuple[int, int] | None = None) -> ClinicalLayout:
    """The video-processor layout a seed draws (``frame_size`` forces the frame's size)."""
    rng = np.random.default_rng([config.seed, CLINICAL_STREAM])
    return ClinicalLayout.random(rng, frame_size, source_size=(config.width, config.height))


def clinical_lumen(box: LumenBox, layout: ClinicalLayout) -> LumenBox:
    """A lumen box in the processor frame: its edges mapped and rounded, its area scaled."""
    x1, y1, x2, y2 = (round(v) for v in layout.transform_box(box.box_xyxy))
    sx, sy = layout.scale_xy
    return dataclasses.replace(box, box_xyxy=(x1, y1, x2, y2), area_px=round(box.area_px * sx * sy))


def write_sequence(
    config: SimConfig, out: str | Path, progress: bool = True, clinical: ClinicalLayout | None = None
) -> Path:
    """frames/*.png, depth/*.png (uint16, 0.01 mm), groundtruth.tum, intrinsics.json, lumens.jsonl,
    trajectory.csv (state and inputs), meta.json, airway.json (the map, with airway.surface.npz;
    see :func:`airway_map`), and em.tum when EM noise is asked for.

    With a ``clinical`` layout the frames are the video processor's (sim.clinical), and everything
    in image coordinates goes with them: depth placed in the field of view (0 outside it), lumen
    boxes and intrinsics mapped; clinical_layout.json records the layout and its true field of view.
    """
    out = _prepare(out)
    (out / "frames").mkdir(exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    sim = Simulation(config)
    camera = clinical.intrinsics(sim.intrinsics) if clinical is not None else sim.intrinsics
    intrinsics = camera.to_json() | {"depth_scale_mm": DEPTH_PNG_SCALE_MM}
    (out / "intrinsics.json").write_text(json.dumps(intrinsics, indent=2))
    if clinical is not None:
        (out / "clinical_layout.json").write_text(json.dumps(clinical.to_json(), indent=2))
    processor = clinical.processor() if clinical is not None else None
    airway_map(sim).save(out / "airway.json")
    with open(out / "lumens.jsonl", "w") as lumens:
        for frame in tqdm(
            sim.frames(), total=len(sim), desc=f"sim seed {config.seed}", disable=not progress, unit="frame"
        ):
            image, depth, boxes = frame.image_bgr, frame.depth_mm, frame.lumens
            if clinical is not None:
                image = processor.compose(image, frame.t_s)
                depth = clinical.place(depth, cv2.INTER_NEAREST)  # no depth blends across an edge
                boxes = [clinical_lumen(b, clinical) for b in boxes]
            cv2.imwrite(str(out / "frames" / f"{frame.seq:06d}.png"), image)
            cv2.imwrite(str(out / "depth" / f"{frame.seq:06d}.png"), depth_to_png(depth))
            lumens.write(
                json.dumps(
                    {
                        "seq": frame.seq,
                        "t": frame.t_s,
                        "branch": frame.branch,
                        "lumens": [b.to_json() for b in boxes],
                    }
                )
                + "\n"
            )
    write_tum(out / "groundtruth.tum", Trajectory(sim.flight.t_s, sim.truth_poses()))
    if config.em_jitter_mm > 0 or config.em_dropout > 0:
        write_tum(out / "em.tum", Trajectory(*sim.em_samples()))
    f = sim.flight
    np.savetxt(
        out / "trajectory.csv",
        np.column_stack([f.t_s, f.q, f.controls, f.branch]),
        delimiter=",",
        header="t_s,x_mm,y_mm,z_mm,phi_rad,theta_rad,v_mm_s,omega_rad_s,gamma_rad_s,branch",
        comments="",
        fmt="%.6f",
    )
    appearance = dataclasses.asdict(sim.appearance)
    if appearance["artefacts"] is None:  # a clean render: meta.json as it was before artefacts existed
        del appearance["artefacts"]
    meta = {
        "config": config_json(config),
        "tree": sim.tree.stats(),
        "targets": list(f.targets),
        "target_lobes": [sim.tree[t].lobe for t in f.targets],
        "appearance": appearance,
        "containment_corrections": f.containment_corrections,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2, default=float))
    return out


def yolo_label(frame: SimFrame, width: int, height: int) -> str:
    rows = []
    for box in frame.lumens:
        x1, y1, x2, y2 = box.box_xyxy
        rows.append(
            f"0 {(x1 + x2) / 2 / width:.6f} {(y1 + y2) / 2 / height:.6f} "
            f"{(x2 - x1) / width:.6f} {(y2 - y1) / height:.6f}"
        )
    return "\n".join(rows) + ("\n" if rows else "")


def write_yolo_dataset(
    out: str | Path,
    train_seeds: list[int],
    val_seeds: list[int],
    base: SimConfig,
    every: int = 5,
    progress: bool = True,
) -> Path:
    """An ultralytics dataset (images/, labels/, dataset.yaml) with aligned depth/ PNGs for the depth net.

    Each seed is its own airway tree and fly-through with randomised appearance;
    ``every``-th frame is kept so that neighbours are not near-duplicates.
    """
    out = _prepare(out)
    counts = {}
    for split, seeds in (("train", train_seeds), ("val", val_seeds)):
        for sub in ("images", "labels", "depth"):
            (out / sub / split).mkdir(parents=True, exist_ok=True)
        n = 0
        for seed in tqdm(seeds, desc=f"dataset {split}", disable=not progress, unit="seq"):
            sim = Simulation(dataclasses.replace(base, seed=seed, randomize=True))
            for frame in sim.frames(step=every):
                name = f"s{seed:05d}_{frame.seq:06d}"
                cv2.imwrite(str(out / "images" / split / f"{name}.png"), frame.image_bgr)
                (out / "labels" / split / f"{name}.txt").write_text(
                    yolo_label(frame, base.width, base.height)
                )
                cv2.imwrite(str(out / "depth" / split / f"{name}.png"), depth_to_png(frame.depth_mm))
                n += 1
        counts[split] = n
    (out / "dataset.yaml").write_text(
        f"path: {out.resolve()}\ntrain: images/train\nval: images/val\nnames:\n  0: lumen\n"
    )
    (out / "dataset.json").write_text(
        json.dumps(
            {
                "train_seeds": train_seeds,
                "val_seeds": val_seeds,
                "every": every,
                "counts": counts,
                "depth_scale_mm": DEPTH_PNG_SCALE_MM,
                "base_config": config_json(base),
            },
            indent=2,
        )
    )
    return out


def draw_box(image: np.ndarray, corners: tuple[int, int, int, int], label: str, colour_bgr) -> None:
    """A labelled rectangle with inclusive pixel corners (x1, y1, x2, y2), drawn in place."""
    x1, y1, x2, y2 = corners
    cv2.rectangle(image, (x1, y1), (x2, y2), colour_bgr, 1)
    cv2.putText(image, label, (x1 + 2, y1 + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour_bgr, 1)


def draw_lumens(image: np.ndarray, frame: SimFrame) -> np.ndarray:
    image = image.copy()
    for box in frame.lumens:
        x1, y1, x2, y2 = box.box_xyxy  # x2, y2 exclusive
        draw_box(image, (x1, y1, x2 - 1, y2 - 1), str(box.branch_id), (80, 255, 80))
    return image


def write_preview(
    out: str | Path, seeds: list[int], per_seed: int, base: SimConfig, boxes: bool, randomize: bool
) -> Path:
    """A contact sheet: one row per seed, frames spread over the fly-through."""
    out = Path(out)
    if not out.parent.is_dir():  # before the rendering, not after it
        raise ConfigError(f"folder does not exist: {out.parent}")
    rows = []
    for seed in seeds:
        sim = Simulation(dataclasses.replace(base, seed=seed, randomize=randomize))
        step = max(1, len(sim) // per_seed)
        frames = itertools.islice(sim.frames(step=step), per_seed)  # render only what the sheet shows
        rows.append(np.hstack([draw_lumens(f.image_bgr, f) if boxes else f.image_bgr for f in frames]))
    cv2.imwrite(str(out), np.vstack(rows))
    return out


def bench_render(
    sizes: list[tuple[int, int]], frames: int, seed: int = 0, ray_strides: tuple[int, ...] = (1,)
) -> list[dict]:
    """Render fps per size and ray stride, pinned to one core, over a real fly-through's poses; a
    stride above 1 that comes after stride 1 in ``ray_strides`` also gives its images' PSNR against
    the exact render's (same poses, same noise)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    results = []
    for width, height in sizes:
        exact: list[np.ndarray] = []
        for stride in ray_strides:
            sim = Simulation(
                SimConfig(
                    seed=seed,
                    duration_s=max(frames / 10.0, 1.0),
                    fps=10,
                    width=width,
                    height=height,
                    ray_stride=stride,
                )
            )
            poses = sim.flight.T_world_cam
            rng = np.random.default_rng(0)
            images = [sim.renderer.render(poses[0], rng).image_bgr]  # also the warm-up
            t0 = time.perf_counter()
            for i in range(1, len(poses)):
                images.append(sim.renderer.render(poses[i], rng, poses[i - 1]).image_bgr)
            render_s = (time.perf_counter() - t0) / (len(poses) - 1)
            t0 = time.perf_counter()
            n = sum(1 for _ in sim.frames())
            frame_s = (time.perf_counter() - t0) / n
            row = {
                "width": width,
                "height": height,
                "ray_stride": stride,
                "frames": len(poses),
                "render_fps": 1 / render_s,
                "render_ms": render_s * 1e3,
                "with_labels_fps": 1 / frame_s,
                "triangles": sim.mesh.n_triangles,
            }
            if stride == 1:
                exact = images
            elif exact:
                row["psnr_db_vs_exact"] = float(
                    np.mean([cv2.PSNR(a, b) for a, b in zip(exact, images, strict=True)])
                )
            results.append(row)
    return results
