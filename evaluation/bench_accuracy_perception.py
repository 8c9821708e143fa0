"""Accuracy of the perception stages on simulator seeds nothing was trained on.

``bronchovo bench depth`` (:func:`bench_depth`) and ``bronchovo bench heading``
(:func:`bench_heading`); each function says what it compares and how it scores.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.depth.heading import HeadingEstimate, lead_lumen, vanishing_heading, weighted_direction
from services.depth.inference import load_depth_estimator
from services.depth.network import depth_metrics
from services.depth.photometric import photometric_depth_mm
from services.detector.model import DetectorParams, LumenDetector
from services.detector.sort import SortTracker
from shared.paths import default_weights
from sim.simulation import SimConfig, Simulation


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if not a.size:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "mean": float(a.mean()),
    }


# The tip's airway radius bins (mm) for the network's scale: the looming cue and the VO take their
# metric scale from it, so a scale that changes as the airway narrows drifts them distally.
RADIUS_BINS_MM = (0.0, 2.5, 4.5, 6.5, float("inf"))


def _scale_by_radius(ratios: list[tuple[float, float]]) -> dict:
    """Per radius bin, the median of the frames' median predicted/true depth, and the spread
    (largest bin over smallest) of those medians."""
    a = np.asarray(ratios, dtype=np.float64).reshape(-1, 2)
    bins = []
    for lo, hi in zip(RADIUS_BINS_MM[:-1], RADIUS_BINS_MM[1:], strict=True):
        sel = (a[:, 0] >= lo) & (a[:, 0] < hi)
        median = float(np.median(a[sel, 1])) if sel.any() else None
        bins.append(
            {
                "radius_mm": [lo, hi if np.isfinite(hi) else None],
                "frames": int(sel.sum()),
                "median_ratio": median,
            }
        )
    medians = [b["median_ratio"] for b in bins if b["median_ratio"] is not None]
    return {"bins": bins, "spread": max(medians) / min(medians) if medians else None}


def bench_depth(seeds: list[int], duration_s: float, every: int, json_path: str | None) -> int:
    """``bronchovo bench depth``: the depth U-Net against the photometric fallback on
    test seeds, AbsRel, RMSE and delta < 1.25, metric and median-scaled; and the network's metric
    scale (median predicted/true depth) by the tip's airway radius, which should not depend on it.
    """
    estimate_depth = load_depth_estimator(default_weights("depth"), threads=2)
    rows: dict[str, list[dict]] = {
        "network_metric": [],
        "network_median_scaled": [],
        "photometric_median_scaled": [],
    }
    ratios: list[tuple[float, float]] = []  # (the tip's airway radius mm, median predicted/true)
    for seed in seeds:
        sim = Simulation(SimConfig(seed=seed, duration_s=duration_s, randomize=True))
        for frame in sim.frames(step=every):
            pred = estimate_depth(frame.image_bgr)
            seen = (frame.depth_mm > 0) & np.isfinite(pred) & (pred > 0)
            if seen.any():
                radius = _place(sim.tree, frame.branch, frame.T_airway_cam[:3, 3])[2]
                ratios.append((radius, float(np.median(pred[seen] / frame.depth_mm[seen]))))
            rows["network_metric"].append(depth_metrics(pred, frame.depth_mm, median_scaled=False))
            rows["network_median_scaled"].append(depth_metrics(pred, frame.depth_mm, median_scaled=True))
            photo = photometric_depth_mm(frame.image_bgr)
            rows["photometric_median_scaled"].append(depth_metrics(photo, frame.depth_mm, median_scaled=True))
    result = {
        k: {m: float(np.mean([r[m] for r in v])) for m in v[0]} | {"frames": len(v)} for k, v in rows.items()
    }
    print(f"bench depth: seeds {seeds} (held out), randomised appearance, every {every}th frame")
    print(f"{'':<28}{'AbsRel':>8}{'RMSE mm':>10}{'d<1.25':>8}")
    for name, m in result.items():
        print(f"{name:<28}{m['abs_rel']:>8.3f}{m['rmse_mm']:>10.2f}{m['delta_1_25']:>8.3f}")
    scale = _scale_by_radius(ratios)
    print("network scale (median predicted/true depth) by the tip's airway radius:")
    for b in scale["bins"]:
        lo, hi = b["radius_mm"]
        cell = f">= {lo:g} mm" if hi is None else f"{lo:g}-{hi:g} mm"
        ratio = "-" if b["median_ratio"] is None else f"{b['median_ratio']:.2f}"
        print(f"  {cell:<12} {ratio:>5} ({b['frames']} frames)")
    if scale["spread"] is not None:
        print(f"  spread (largest over smallest): {scale['spread']:.2f}x")
    if json_path:
        Path(json_path).write_text(json.dumps(result | {"scale_by_radius": scale}, indent=2))
    return 0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


SITUATIONS = ("straight", "approach", "carina", "entered", "near_wall")
NEAR_WALL_FRACTION = 0.35  # of the radius: the tip's distance to the wall below this is "near the wall"
APPROACH_RADII = 5.0  # within this many end radii of a branch's end (with children): approaching
ENTERED_RADII = 1.5  # within this many start radii into a child: just entered it


def _place(tree, branch_id: int, p_airway: np.ndarray) -> tuple[float, float, float]:
    """The tip's distance along its branch, to the wall and the branch's radius there, mm."""
    b = tree[branch_id]
    rel = np.asarray(p_airway, dtype=np.float64) - b.start
    s = float(rel @ b.direction)
    radius = float(b.radius_at(s / max(b.length_mm, 1e-9)))
    return s, radius - float(np.linalg.norm(rel - s * b.direction)), radius


def _within_a_radius_of_a_carina(b, s: float) -> bool:
    return bool(b.children) and b.length_mm - s < b.radius_end_mm


def at_carina(tree, branch_id: int, p_airway: np.ndarray) -> bool:
    """Within one end radius of the end of a branch that has children (truth only)."""
    return _within_a_radius_of_a_carina(tree[branch_id], _place(tree, branch_id, p_airway)[0])


def heading_situation(tree, branch_id: int, p_airway: np.ndarray) -> str:
    """Where the tip is, for the heading's error by situation (truth only: a benchmark's label).

    In order of precedence: ``near_wall``; ``carina`` (:func:`at_carina`); ``entered`` (within
    ENTERED_RADII start radii of a child's start); ``approach`` (within APPROACH_RADII end radii of a
    branch's end with children); ``straight``.
    """
    b = tree[branch_id]
    s, to_wall, radius = _place(tree, branch_id, p_airway)
    if to_wall < NEAR_WALL_FRACTION * radius:
        return "near_wall"
    if _within_a_radius_of_a_carina(b, s):
        return "carina"
    if b.parent is not None and s < ENTERED_RADII * b.radius_start_mm:
        return "entered"
    if b.children and b.length_mm - s < APPROACH_RADII * b.radius_end_mm:
        return "approach"
    return "straight"


def path_branches(tree, branches: list[int], carina: list[bool]) -> list[int]:
    """Per frame, the branch whose axis is the path's direction: at a carina (``carina``, from
    :func:`at_carina`, near the wall too), the child the tip enters next (if it goes on into one),
    else the tip's own branch."""
    out = list(branches)
    following = None  # the next frame's branch that differs from the current run's
    for i in range(len(branches) - 1, -1, -1):
        if i + 1 < len(branches) and branches[i + 1] != branches[i]:
            following = branches[i + 1]
        if carina[i] and following is not None and tree[following].parent == branches[i]:
            out[i] = following
    return out


LEAD_BOOST = 3.0  # the lead-weighted variant: the lead lumen's weight tripled


def bench_heading(seeds: list[int], duration_s: float, json_path: str | None) -> int:
    """``bronchovo bench heading``: the vanishing-point heading's angle to the true
    airway direction (the axis of the branch the tip is in, in the camera frame),
    over fly-throughs on evaluation seeds, for these pipelines: ours (detector,
    SORT, depth U-Net), with photometric depth instead, and an oracle that feeds
    the paper's heading the simulator's own lumen boxes and depth, which isolates
    the error of the method from that of perception. The optical axis itself,
    taken as the heading, is the baseline every pipeline must beat.

    Each error is also reported by situation (:func:`heading_situation`: straight, approaching a
    carina, at the carina, just into the child, near the wall) and against a second truth, the
    *path* direction (:func:`path_branches`): within one radius of a branch's end the tip's branch is
    still the parent, but the scope is already turning into the child it enters next, which is the
    direction a heading there should give (the issue: "the motion goes into one child"); a frame near
    the wall there counts as at the carina for this truth too, because the view is already the
    child's. Both truths are printed; the overall figures keep the branch axis, as before.

    Three more rows study the lead lumen (:func:`services.depth.heading.lead_lumen`): ours with the
    lead's weight tripled, and the same with the lead the truth would pick (the ray nearest the path's
    direction), a ceiling for any rule; and the share of frames with two or more lumens where the
    lead is that ray, by situation.
    """
    detector = LumenDetector(default_weights("detector"), params=DetectorParams(threads=2))
    estimate_depth = load_depth_estimator(default_weights("depth"), threads=2)
    names = ("ours", "ours_lead_x3", "lead_by_truth_x3", "photometric_depth", "oracle", "optical_axis")
    # Per pipeline: (situation, error to the branch axis, error to the path direction) per valid heading.
    errors: dict[str, list[tuple[str, float, float]]] = {name: [] for name in names}
    # Per situation, frames with two or more lumens: [lead right, frames]. Right: the lead is the lumen
    # whose ray is nearest the path's direction (at a carina, the child the scope goes into).
    lead_hits: dict[str, list[int]] = {sit: [0, 0] for sit in SITUATIONS}
    frames_total = 0
    for seed in seeds:
        sim = Simulation(SimConfig(seed=seed, duration_s=duration_s))
        tracker = SortTracker()
        K = sim.intrinsics.K
        frames: list[tuple[np.ndarray, int, str, dict[str, np.ndarray], HeadingEstimate]] = []
        carina: list[bool] = []
        for frame in sim.frames():
            det = detector.detect(frame.image_bgr)
            tracks = tracker.update(det.boxes_xyxy, det.scores)
            boxes = np.array([t.box_xyxy for t in tracks]).reshape(-1, 4)
            ids = np.array([t.track_id for t in tracks], dtype=np.int64)
            ours_depth = estimate_depth(frame.image_bgr)
            variants = {
                "photometric_depth": (photometric_depth_mm(frame.image_bgr), boxes),
                "oracle": (frame.depth_mm, np.array([b.box_xyxy for b in frame.lumens]).reshape(-1, 4)),
            }
            # "optical_axis" is no estimate at all (d = [0, 0, 1]): the bar any heading must clear.
            headings = {"optical_axis": np.array([0.0, 0.0, 1.0])}
            ours = vanishing_heading(ours_depth, boxes, K, ids)
            if ours.valid:
                headings["ours"] = ours.d_cam
                headings["ours_lead_x3"] = weighted_direction(ours.rays, lead_lumen(ours.rays), LEAD_BOOST)
            for name, (depth, b) in variants.items():
                heading = vanishing_heading(depth, b, K)
                if heading.valid:
                    headings[name] = heading.d_cam
            situation = heading_situation(sim.tree, frame.branch, frame.T_airway_cam[:3, 3])
            frames.append((frame.T_airway_cam[:3, :3], frame.branch, situation, headings, ours))
            carina.append(at_carina(sim.tree, frame.branch, frame.T_airway_cam[:3, 3]))
        frames_total += len(frames)
        path = path_branches(sim.tree, [f[1] for f in frames], carina)
        for (R_world_cam, branch, situation, headings, ours), along in zip(frames, path, strict=True):
            d_axis = R_world_cam.T @ sim.tree[branch].direction
            d_path = R_world_cam.T @ sim.tree[along].direction
            if ours.valid:
                # A ceiling for any lead rule, in the benchmark only: the lead the truth would pick.
                right = max(ours.rays, key=lambda r: float(r.ray_cam @ d_path))
                headings["lead_by_truth_x3"] = weighted_direction(ours.rays, right, LEAD_BOOST)
                if len(ours.rays) >= 2:
                    lead_hits[situation][0] += int(ours.lead_track_id == right.track_id)
                    lead_hits[situation][1] += 1
            for name, d in headings.items():
                errors[name].append((situation, _angle_deg(d, d_axis), _angle_deg(d, d_path)))
    result = {}
    for name, rows in errors.items():
        axis = [e for _, e, _ in rows]
        result[name] = _summary(axis) | {
            "valid_fraction": len(axis) / max(frames_total, 1),
            "path": _summary([e for _, _, e in rows]),
            "by_situation": {
                sit: {
                    "axis": _summary([e for s, e, _ in rows if s == sit]),
                    "path": _summary([e for s, _, e in rows if s == sit]),
                }
                for sit in SITUATIONS
            },
        }
    print(
        f"bench heading: seeds {seeds}, {duration_s:g} s each, {frames_total} frames; "
        f"error to the true airway direction, degrees"
    )
    print(f"{'pipeline':<20}{'median':>8}{'p90':>8}{'mean':>8}{'valid':>8}   path: median, p90")
    for name, s in result.items():
        if s["n"]:
            print(
                f"{name:<20}{s['median']:>8.1f}{s['p90']:>8.1f}{s['mean']:>8.1f}{s['valid_fraction']:>8.2f}"
                f"{s['path']['median']:>15.1f}{s['path']['p90']:>6.1f}"
            )
    for truth, words in (("axis", "the branch axis"), ("path", "the path direction")):
        print(f"by situation, median / p90, against {words}:")
        print(f"{'pipeline':<20}" + "".join(f"{sit:>14}" for sit in SITUATIONS))
        for name, s in result.items():
            cells = [s["by_situation"][sit][truth] for sit in SITUATIONS]
            print(
                f"{name:<20}"
                + "".join(f"{c['median']:>7.1f}{c['p90']:>7.1f}" if c["n"] else f"{'-':>14}" for c in cells)
            )
    n = {sit: result["optical_axis"]["by_situation"][sit]["axis"]["n"] for sit in SITUATIONS}
    print("frames by situation: " + ", ".join(f"{sit} {k}" for sit, k in n.items()))
    lead = {sit: {"right": h[0], "frames": h[1]} for sit, h in lead_hits.items()}
    print(
        "lead lumen right (nearest the path's direction), frames with two or more lumens: "
        + ", ".join(
            f"{sit} {h['right'] / h['frames']:.0%} of {h['frames']}" for sit, h in lead.items() if h["frames"]
        )
    )
    if json_path:
        Path(json_path).write_text(json.dumps(result | {"lead_lumen": lead}, indent=2))
    return 0
