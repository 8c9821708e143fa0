"""``bronchovo bench navigation``: the tip's place in the pre-operative airway map, scored without alignment.

Simulated procedures go through the real perception once (:func:`record`, cached); each row's
estimator then runs on what perception published and is scored in the map frame (:func:`evaluate`).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shared.code_digest import code_digest

log = logging.getLogger(__name__)

FPS = 10.0
BREATHING_MM = 20.0  # peak distal displacement; the paper says up to 25 mm
BLACKOUT_S = 3.0
CACHE_VERSION = 1
# Evaluation seeds whose 60 s fly-through goes into each lobe (chosen from the operator's own
# target order, sim/trajectory._pick_targets, as `sim sequence` records it in target_lobes):
# LLL, RLL, RML, RUL, LUL, then one more of LLL, RML, RUL.
DEFAULT_SEEDS = (300, 301, 304, 309, 318, 307, 313, 310)
DEFAULT_DURATION_S = 60.0
EXTERNAL_SEED = 305  # its tree is written out as an external surface + centreline
EXTERNAL_DURATION_S = 60.0


@dataclasses.dataclass
class Recorded:
    """One procedure as the perception published it, with the truth for scoring."""

    seed: int
    duration_s: float
    external: bool
    t_s: np.ndarray  # (N,)
    seq: np.ndarray  # (N,)
    T_airway_cam: np.ndarray  # (N, 4, 4) truth in the map's frame (scoring only)
    T_world_cam: np.ndarray  # (N, 4, 4) truth with breathing (scoring only)
    branch: np.ndarray  # (N,) true branch (scoring only)
    vo: list[bytes]  # VoPose msgpack per frame
    heading: list[bytes]  # Heading msgpack per frame
    looming: list[bytes | None]  # Looming msgpack per frame (None on the first)
    vo_s: np.ndarray  # (N,) seconds in the VO core's update_frame
    centreline_json: str | None  # the external airway's centreline file (None: the sim tree of ``seed``)
    seconds_to_record: float
    generations: int = 7  # of the procedural tree (TreeParams.generations; the smoke test uses fewer)


def _sim_config(seed: int, duration_s: float, external_dir: Path | None, width: int, generations: int = 7):
    from sim.simulation import SimConfig
    from sim.tree import TreeParams

    kwargs = {}
    if external_dir is not None:
        kwargs = dict(
            mesh_path=str(external_dir / "airway.stl"), centreline_path=str(external_dir / "centreline.json")
        )
    return SimConfig(
        seed=seed,
        duration_s=duration_s,
        fps=FPS,
        width=width,
        height=width,
        randomize=True,
        breathing_mm=BREATHING_MM,
        tree=TreeParams(generations=generations),
        **kwargs,
    )


def write_external(seed: int, out: Path, generations: int = 7) -> Path:
    """A sim tree written as an external airway: its mesh as STL, its centreline as JSON."""
    import trimesh

    from sim.mesh import cached_mesh_from_tree
    from sim.tree import TreeParams, generate_tree

    tree = generate_tree(seed, TreeParams(generations=generations))
    mesh = cached_mesh_from_tree(tree)
    out.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(out / "airway.stl")
    rows = [
        {
            "id": b.id,
            "parent": b.parent,
            "points": [b.start.tolist(), b.end.tolist()],
            "radius": float(0.5 * (b.radius_start_mm + b.radius_end_mm)),
        }
        for b in tree.branches
    ]
    (out / "centreline.json").write_text(json.dumps({"branches": rows}))
    return out


WEIGHT_SUFFIXES = (".pt", ".onnx")  # the files in models/ that a perception service loads


def _cache_key(seed: int, duration_s: float, external: bool, width: int, generations: int) -> str:
    from shared.paths import models_dir

    h = hashlib.sha256()
    h.update(f"{CACHE_VERSION}:{seed}:{duration_s}:{external}:{width}:{BREATHING_MM}:{FPS}".encode())
    if generations != 7:
        h.update(f":g{generations}".encode())
    # New weights or new perception code: new perception outputs. Their content, not their file times,
    # so that a fresh clone of the same weights and code finds the recordings already made. The weights
    # only: a model card's text changes no output.
    weights = [models_dir() / n for n in sorted(os.listdir(models_dir())) if n.endswith(WEIGHT_SUFFIXES)]
    for p in weights:
        if p.is_file():
            h.update(f"{p.name}:".encode() + hashlib.sha256(p.read_bytes()).digest())
    for p in _perception_files():  # their code, not its comments or docstrings
        if p.is_file():
            h.update(f"{p.name}:".encode() + code_digest(p))
    return h.hexdigest()[:16]


# What makes the cached measurements: the simulator, the perception services and how the bench runs
# them (the localiser and the observer are replayed on every run, so they are not here).
PERCEPTION_CODE = ("sim", "services/detector", "services/depth", "services/vo", "evaluation/offline.py")


def _perception_files() -> list[Path]:
    """PERCEPTION_CODE's files: a folder's Python files in a fixed order, a file as it is."""
    root = Path(__file__).resolve().parent.parent
    out: list[Path] = []
    for entry in PERCEPTION_CODE:
        path = root / entry
        out += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    return out


def record(
    seed: int, duration_s: float, external: bool = False, width: int = 256, generations: int = 7
) -> Recorded:
    """Render a procedure, run the perception and the VO on it, and cache what they published.

    The perception is the real one (the detector, the depth service and the flow VO, built from
    their services' default flags as ``evaluation/offline.py`` builds them); what they publish is
    cached on disk (``~/.cache/bronchovo/nav/``, or ``$BRONCHOVO_CACHE/nav``) so re-runs cost only
    the estimators.
    """
    from sim.mesh import cache_dir

    key = _cache_key(seed, duration_s, external, width, generations)
    path = cache_dir("nav") / f"seq{seed}{'-ext' if external else ''}-{key}.pkl"
    if path.exists():
        try:
            with path.open("rb") as f:
                return pickle.load(f)
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError):
            log.warning("navigation cache %s unreadable; recording again", path)
    import cv2

    from evaluation.offline import DEPTH_LAG_FRAMES, Perception, _core
    from evaluation.sequences import frame_message
    from sim.simulation import Simulation

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - the bench needs torch for the perception anyway
        pass
    start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        ext_dir = write_external(seed, Path(tmp), generations) if external else None
        sim = Simulation(_sim_config(seed, duration_s, ext_dir, width, generations))
        centreline_json = (ext_dir / "centreline.json").read_text() if ext_dir else None
        perception = Perception()
        vo = _core("vo", ())
        depth_history = []
        rows: dict[str, list] = {k: [] for k in ("t", "seq", "Ta", "Tw", "b", "vo", "h", "l", "vo_s")}
        for f in sim.frames():
            frame = frame_message(f, sim.intrinsics.K)
            _lumens, depth, heading = perception.process(frame)
            depth_history.append(depth)
            if len(depth_history) > DEPTH_LAG_FRAMES:
                vo.update_depth(depth_history.pop(0))
            t0 = time.perf_counter()
            pose, looming = vo.update_frame(frame)
            rows["vo_s"].append(time.perf_counter() - t0)
            rows["t"].append(f.t_s)
            rows["seq"].append(f.seq)
            rows["Ta"].append(f.T_airway_cam)
            rows["Tw"].append(f.T_world_cam)
            rows["b"].append(f.branch)
            rows["vo"].append(pose.to_msgpack())
            rows["h"].append(heading.to_msgpack())
            rows["l"].append(None if looming is None else looming.to_msgpack())
            if f.seq % 100 == 0:
                log.info("seed %d: frame %d/%d", seed, f.seq, len(sim))
    rec = Recorded(
        seed,
        duration_s,
        external,
        np.array(rows["t"]),
        np.array(rows["seq"]),
        np.array(rows["Ta"]),
        np.array(rows["Tw"]),
        np.array(rows["b"]),
        rows["vo"],
        rows["h"],
        rows["l"],
        np.array(rows["vo_s"]),
        centreline_json,
        time.monotonic() - start,
        generations,
    )
    tmp_path = path.with_suffix(".tmp")
    with tmp_path.open("wb") as f:
        pickle.dump(rec, f)
    tmp_path.replace(path)
    return rec


# --- replaying the recorded measurements into each estimator -------------------------------------


def airway_of(rec: Recorded):
    """The map a clinician would load for this procedure (from the CT: here, the airway's own geometry)."""
    from shared.airway_map import AirwayMap

    if rec.centreline_json is None:
        from sim.tree import TreeParams, generate_tree

        return AirwayMap.from_tree(generate_tree(rec.seed, TreeParams(generations=rec.generations)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "centreline.json"
        path.write_text(rec.centreline_json)
        return AirwayMap.load(path, frame="sim")


def decoded(rec: Recorded):
    """Per frame: (VoPose, Heading, Looming | None)."""
    from shared.messages import Heading, Looming, VoPose

    return [
        (VoPose.from_msgpack(v), Heading.from_msgpack(h), None if lo is None else Looming.from_msgpack(lo))
        for v, h, lo in zip(rec.vo, rec.heading, rec.looming, strict=True)
    ]


# Where each filter seed's blackout is centred, as a share of the run (cycled): one place in the
# middle passed on every run while blackouts at a quarter and three quarters of the same procedures
# failed one in ten (scratch relocpos.py), so each filter seed blacks out somewhere else.
BLACKOUT_AT = (0.5, 0.25, 0.75)


def blackout_mask(n: int, fps: float = FPS, blackout_s: float = BLACKOUT_S, at: float = 0.5) -> np.ndarray:
    """Frames with no measurement: ``blackout_s`` centred at ``at`` of the run."""
    mask = np.zeros(n, bool)
    k = int(round(blackout_s * fps))
    start = min(max(0, int(round(at * n)) - k // 2), max(0, n - k))
    mask[start : start + k] = True
    return mask


def run_map(
    rec: Recorded, airway, messages, blackout: np.ndarray | None = None, config=None, seed: int | None = None
):
    """The map-aided localiser over the recorded measurements, fed as the observer service feeds it
    (:class:`~services.observer.map_mode.MapNavigator`): (T_map_cam (N,4,4), top-3, s per step)."""
    from services.observer.map_mode import MapNavigator

    nav = MapNavigator(airway, config=config, seed=rec.seed if seed is None else seed)
    poses, tops, seconds = [], [], []
    for i, (vo, heading, looming) in enumerate(messages):
        t = vo.stamp_ns / 1e9
        blind = blackout is not None and blackout[i]
        t0 = time.perf_counter()
        if blind:
            nav.step(t, None, None, None)
        else:
            nav.step(t, vo, heading, looming)
        seconds.append(time.perf_counter() - t0)
        est = nav.localiser.latest
        poses.append(est.T_map_cam)
        tops.append([b for b, _p in est.top3])
    return np.array(poses), tops, np.array(seconds)


def run_observer(messages, blackout: np.ndarray | None = None):
    """The paper's observer, built from the observer service's default flags, over the recorded messages:
    (T_world_cam per frame or None, s per frame in its update calls)."""
    from evaluation.offline import Branch
    from shared.messages import FusedState

    core = Branch.make_observer(())
    poses: dict[int, np.ndarray] = {}
    seconds = np.zeros(len(messages))
    for i, (vo, heading, looming) in enumerate(messages):
        if blackout is not None and blackout[i]:
            continue
        t0 = time.perf_counter()
        out = []
        for m in (vo, heading, looming):
            if m is not None:
                out += core.update(m)
        seconds[i] = time.perf_counter() - t0
        for state in out:
            if isinstance(state, FusedState):
                poses[state.seq] = state.T_world_cam()
    for state in core.poll(float("inf")):
        poses[state.seq] = state.T_world_cam()
    seqs = [vo.seq for vo, _h, _l in messages]
    return [poses.get(q) for q in seqs], seconds


def _fill(poses: list[np.ndarray | None]) -> np.ndarray:
    """Frames without an estimate hold the previous one (the estimate a user would still see)."""
    out, last = [], np.eye(4)
    for T in poses:
        last = T if T is not None else last
        out.append(last)
    return np.array(out)


def _branch_of(airway, positions: np.ndarray, tree_to_map: dict[int, int]) -> np.ndarray:
    b, _s, _d = airway.nearest(positions)
    return b


def top1_misses(airway, tops: list[list[int]], truth_branch: np.ndarray) -> dict[str, float]:
    """Where the top-1 branch is wrong, as shares of all frames: ``branch_early``, already in a branch
    below the true one (past a carina the scope has not reached); ``branch_late``, still in one above
    it; ``branch_off_path``, neither (a sibling, another lobe). Early and late are timing at a
    carina; off the path is a wrong turn."""
    early = late = off = 0
    for t, b in zip(tops, truth_branch, strict=True):
        e = t[0] if t else None
        if e == b:
            continue
        if e is not None and int(b) in airway.ancestors(int(e)):
            early += 1
        elif e is not None and int(e) in airway.ancestors(int(b)):
            late += 1
        else:
            off += 1
    n = max(1, len(tops))
    return {"branch_early": early / n, "branch_late": late / n, "branch_off_path": off / n}


def _scores(
    T_est_map: np.ndarray, rec: Recorded, tops: list[list[int]], truth_branch: np.ndarray, airway
) -> dict[str, float]:
    err = np.linalg.norm(T_est_map[:, :3, 3] - rec.T_airway_cam[:, :3, 3], axis=1)
    err_world = np.linalg.norm(T_est_map[:, :3, 3] - rec.T_world_cam[:, :3, 3], axis=1)
    top1 = np.array([len(t) > 0 and t[0] == b for t, b in zip(tops, truth_branch, strict=True)])
    top3 = np.array([b in t[:3] for t, b in zip(tops, truth_branch, strict=True)])
    return {
        "ate_mm": float(err.mean()),
        "ate_rmse_mm": float(np.sqrt(np.mean(err**2))),
        "within_5mm": float(np.mean(err < 5.0)),
        "within_10mm": float(np.mean(err < 10.0)),
        "branch_top1": float(top1.mean()),
        "branch_top3": float(top3.mean()),
        "ate_world_mm": float(err_world.mean()),
        "ate_world_rmse_mm": float(np.sqrt(np.mean(err_world**2))),
    } | top1_misses(airway, tops, truth_branch)


def relocalisation_s(
    T_est_map: np.ndarray,
    tops: list[list[int]],
    rec: Recorded,
    truth_branch: np.ndarray,
    blackout: np.ndarray,
) -> float | None:
    """Seconds from the blackout's end until the estimate is within 10 mm and on the right branch
    (and stays so for 0.5 s); None if it never is."""
    end = int(np.flatnonzero(blackout)[-1]) + 1
    err = np.linalg.norm(T_est_map[:, :3, 3] - rec.T_airway_cam[:, :3, 3], axis=1)
    good = (err < 10.0) & np.array(
        [len(t) > 0 and t[0] == b for t, b in zip(tops, truth_branch, strict=True)]
    )
    hold = max(1, int(round(0.5 * FPS)))
    for i in range(end, len(good) - hold + 1):
        if good[i : i + hold].all():
            return float(rec.t_s[i] - rec.t_s[end - 1] - 1.0 / FPS) if i > end else 0.0
    return None


def _truth_branches_in_map(rec: Recorded, airway) -> np.ndarray:
    """The true branch of each frame as a map branch id (the external map may number branches its own way)."""
    if rec.centreline_json is None:
        return rec.branch.copy()
    from sim.mesh import load_centreline

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.json"
        path.write_text(rec.centreline_json)
        tree = load_centreline(path)
    mids = np.array([(b.start + b.end) / 2 for b in tree.branches])
    ids, _s, _d = airway.nearest(mids)
    return np.array([ids[b] for b in rec.branch])


def evaluate(rec: Recorded, config=None, filter_seeds: int = 1) -> dict:
    """Every row's scores on one recorded procedure.

    Rows:

    - ``vo``: the VO's pose alone, its world put into the map with the default
      registration (trachea entry, x down the trachea; see
      ``services/observer/map_localiser.Registration``);
    - ``observer``: the paper's observer as the observer service builds it from its
      default flags, its world put into the map the same way;
    - ``map``: the map-aided localiser (``services/observer/map_localiser.py``), from the default
      start: in the trachea, in the standard view from the patient's head (the simulator's operator
      starts so), the roll held to within 20 degrees;
    - ``map_unknown_roll``: the same with the start view unknown (``--start-view unknown``): the roll
      about the trachea found at the first carina.

    Scores, per frame, in the map frame with no alignment: against
    ``SimFrame.T_airway_cam`` (the tip in the airway's own static frame, breathing
    taken out: the map's frame). The world-frame figure, against ``T_world_cam``
    (breathing included), is reported beside it. Branch accuracy per frame: top-1
    and top-3 (the VO and observer rows have one answer, the branch of the nearest
    centreline point). Relocalisation: a second run of each estimator in which no
    measurement reaches it for ``BLACKOUT_S`` in the middle of the run (a map row's
    filter seed k at ``BLACKOUT_AT[k]`` of it instead: the middle, a quarter, three
    quarters, and the worst is reported); the time
    from the blackout's end until the estimate is within 10 mm of the truth and on
    the right branch (for the ``vo`` row the VO's cached pose carries on unseeing,
    so it has no figure). fps: one core, the estimator's own update alone
    (perception is not counted): the map navigator's ``step`` (the localiser's update), the observer core's
    ``update`` calls, the VO core's ``update_frame``.

    The truth (``T_airway_cam``, ``T_world_cam``, branch) is read only to score.

    The map rows are a particle filter, whose figures on one procedure depend on its random draws
    (seen: procedure 307 at 3.1, 12.9 or 13.6 mm ATE by the filter seed alone); with
    ``filter_seeds`` > 1 each map row runs that many times (filter seeds ``rec.seed + 1000 k``) and
    reports the mean of every figure, the worst relocalisation, and each run's ATE in
    ``ate_mm_runs``.
    """
    from services.observer.map_localiser import Registration

    airway = airway_of(rec)
    messages = decoded(rec)
    truth_branch = _truth_branches_in_map(rec, airway)
    reg = Registration.default(airway)
    blackout = blackout_mask(len(messages))
    rows: dict[str, dict] = {}
    # VO alone: its world put into the map by the default registration.
    T_vo = reg.apply(np.array([vo.T_world_cam for vo, _h, _l in messages]))
    b_vo = _branch_of(airway, T_vo[:, :3, 3], {})
    rows["vo"] = _scores(T_vo, rec, [[int(b)] for b in b_vo], truth_branch, airway)
    rows["vo"]["fps"] = float(1.0 / max(rec.vo_s.mean(), 1e-9))
    rows["vo"]["relocalise_s"] = None
    # The paper's observer, the same way.
    obs, obs_s = run_observer(messages)
    T_obs = reg.apply(_fill(obs))
    b_obs = _branch_of(airway, T_obs[:, :3, 3], {})
    rows["observer"] = _scores(T_obs, rec, [[int(b)] for b in b_obs], truth_branch, airway)
    rows["observer"]["fps"] = float(1.0 / max(obs_s.mean(), 1e-9))
    obs_b, _ = run_observer(messages, blackout)
    T_obs_b = reg.apply(_fill(obs_b))
    b_obs_b = _branch_of(airway, T_obs_b[:, :3, 3], {})
    rows["observer"]["relocalise_s"] = relocalisation_s(
        T_obs_b, [[int(b)] for b in b_obs_b], rec, truth_branch, blackout
    )
    # The map-aided localiser, from the default start view, and with the roll at the start unknown.
    from services.observer.map_localiser import MapLocaliserConfig

    config = config or MapLocaliserConfig()
    unknown_roll = dataclasses.replace(config, start_view="unknown")
    for row, cfg in (("map", config), ("map_unknown_roll", unknown_roll)):
        runs, relocs = [], []
        for k in range(max(1, filter_seeds)):
            seed = rec.seed + 1000 * k
            T_map, tops, map_s = run_map(rec, airway, messages, config=cfg, seed=seed)
            fps = float(1.0 / max(map_s.mean(), 1e-9))
            runs.append(_scores(T_map, rec, tops, truth_branch, airway) | {"fps": fps})
            seed_blackout = blackout_mask(len(messages), at=BLACKOUT_AT[k % len(BLACKOUT_AT)])
            T_map_b, tops_b, _ = run_map(rec, airway, messages, seed_blackout, config=cfg, seed=seed)
            relocs.append(relocalisation_s(T_map_b, tops_b, rec, truth_branch, seed_blackout))
        rows[row] = {key: float(np.mean([r[key] for r in runs])) for key in runs[0]}
        rows[row]["relocalise_s"] = None if None in relocs else float(max(relocs))
        rows[row]["ate_mm_runs"] = [r["ate_mm"] for r in runs]
    lobes = sorted({airway[int(b)].lobe for b in truth_branch} - {"trachea", "RMB", "LMB", "BI"})
    return {
        "seed": rec.seed,
        "duration_s": rec.duration_s,
        "external": rec.external,
        "frames": len(rec.t_s),
        "lobes": lobes,
        "branches_visited": int(len(set(truth_branch.tolist()))),
        "rows": rows,
    }


ROWS = ("vo", "observer", "map", "map_unknown_roll")
MEAN_KEYS = (
    "ate_mm",
    "ate_rmse_mm",
    "within_5mm",
    "within_10mm",
    "branch_top1",
    "branch_top3",
    "branch_early",
    "branch_late",
    "branch_off_path",
    "ate_world_mm",
    "fps",
)


def _fmt_reloc(x) -> str:
    return "never" if x is None else f"{x:.1f}"


def table(per_sequence: list[dict], mean: dict) -> str:
    head = (
        "| procedure | row | ATE mean / RMSE mm | within 5 / 10 mm | branch top-1 / top-3 "
        "| world ATE mm | relocalise s | fps |"
    )
    lines = [head, "|" + " --- |" * 8]

    def cells(r):
        return (
            f"{r['ate_mm']:.1f} / {r['ate_rmse_mm']:.1f} | {r['within_5mm']:.0%} / {r['within_10mm']:.0%} | "
            f"{r['branch_top1']:.0%} / {r['branch_top3']:.0%} | {r['ate_world_mm']:.1f} | "
            f"{_fmt_reloc(r.get('relocalise_s')) if 'relocalise_s' in r else '-'} | {r['fps']:.0f} |"
        )

    for s in per_sequence:
        name = (
            f"{'ext ' if s['external'] else ''}{s['seed']}, {s['duration_s']:.0f} s, {','.join(s['lobes'])}"
        )
        for row in ROWS:
            lines.append(f"| {name} | {row} | " + cells(s["rows"][row]))
    for row in ROWS:
        m = dict(mean[row])
        m["relocalise_s"] = m.get("relocalise_s_max")
        lines.append(f"| **mean** | **{row}** | " + cells(m))
    return "\n".join(lines)


def summarise(per_sequence: list[dict]) -> dict:
    mean = {}
    for row in ROWS:
        m = {k: float(np.mean([s["rows"][row][k] for s in per_sequence])) for k in MEAN_KEYS}
        relocs = [s["rows"][row].get("relocalise_s") for s in per_sequence]
        known = [r for r in relocs if r is not None]
        m["relocalise_s_mean"] = float(np.mean(known)) if known else None
        m["relocalise_s_max"] = None if (not relocs or None in relocs) else float(max(relocs))
        m["relocalised_share"] = float(np.mean([r is not None for r in relocs])) if row != "vo" else 0.0
        mean[row] = m
    return mean


def parse_seeds(text: str) -> list[int]:
    """``A-B`` (inclusive) or ``A,B,C``."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part.strip()[1:]:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def main(
    seeds: list[int] | None = None,
    durations: list[float] | None = None,
    json_path: str | None = None,
    external: bool = True,
    width: int = 256,
    generations: int = 7,
    filter_seeds: int = 1,
) -> int:
    """Run the benchmark; print the per-procedure table (markdown) and write the JSON (``mean`` per row).

    Procedures: simulated fly-throughs (evaluation seeds, randomised appearance,
    breathing on) whose operator visits leaves of every lobe across the set, plus
    one fly-through in an external surface with a centreline (a sim tree written to
    STL and to the centreline JSON that ``sim --mesh --centreline`` reads), so the
    external path is exercised. Each goes through the real perception once (:func:`record`).
    """
    seeds = list(DEFAULT_SEEDS) if seeds is None else list(seeds)
    durations = [DEFAULT_DURATION_S] if not durations else list(durations)
    if len(durations) == 1:
        durations = durations * len(seeds)
    if len(durations) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds but {len(durations)} durations")
    started = time.monotonic()
    per_sequence = []
    jobs = [(s, d, False) for s, d in zip(seeds, durations, strict=True)]
    if external:
        jobs.append((EXTERNAL_SEED, durations[0] if seeds else EXTERNAL_DURATION_S, True))
    for seed, duration, ext in jobs:
        rec = record(seed, duration, external=ext, width=width, generations=generations)
        t0 = time.monotonic()
        result = evaluate(rec, filter_seeds=filter_seeds)
        result["seconds_to_score"] = time.monotonic() - t0
        result["seconds_to_record"] = rec.seconds_to_record
        per_sequence.append(result)
        r = result["rows"]["map"]
        back = (
            "never relocalised" if r["relocalise_s"] is None else f"relocalised in {r['relocalise_s']:.1f} s"
        )
        print(
            f"{'external ' if ext else ''}seed {seed} ({duration:g} s, {','.join(result['lobes'])}): map ATE "
            f"{r['ate_mm']:.1f} mm, {r['within_5mm']:.0%} within 5 mm, top-1 {r['branch_top1']:.0%} "
            f"(wrong: {r['branch_early']:.1%} early, {r['branch_late']:.1%} late, "
            f"{r['branch_off_path']:.1%} off the path), "
            f"{back}; observer ATE "
            f"{result['rows']['observer']['ate_mm']:.1f} mm, vo {result['rows']['vo']['ate_mm']:.1f} mm",
            flush=True,
        )
    mean = summarise(per_sequence)
    text = (
        "# bench navigation: the tip in the airway map, no alignment\n\n"
        "Scored in the map frame against the truth with the breathing displacement taken out "
        "(`T_airway_cam`); world ATE is against `T_world_cam` (breathing included). fps: one core, "
        "each estimator's own update only (the map navigator's `step`; the observer core's `update` "
        "calls; the VO core's `update_frame`), perception not counted. relocalise: seconds after a "
        f"{BLACKOUT_S:g} s blackout (no measurements) until within 10 mm on the right branch, the worst "
        "of the map rows' filter seeds, each blacked out at its own place (centred at "
        f"{', '.join(f'{a:g}' for a in BLACKOUT_AT[:filter_seeds])} of the run; the observer's at 0.5); "
        f"the mean row gives the worst. Map rows: the mean of {filter_seeds} filter seed(s) per procedure "
        "(`--filter-seeds`). A wrong top-1 branch is early (already below the true branch), late "
        "(still above it) or off the path (JSON: `branch_early`, `branch_late`, `branch_off_path`)."
        "\n\n" + table(per_sequence, mean)
    )
    print("\n" + text)
    print(f"\n{len(jobs)} procedures in {time.monotonic() - started:.0f} s")
    result = {
        "rows": list(ROWS),
        "per_sequence": per_sequence,
        "mean": mean,
        "blackout_s": BLACKOUT_S,
        "filter_seeds": filter_seeds,
    }
    if json_path:
        Path(json_path).write_text(json.dumps(result, indent=1))
        print(f"figures: {json_path}")
    return 0


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text}: need 1 or more")
    return n


def _parse_durations(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``bronchovo bench navigation`` (and of ``python -m evaluation.bench_navigation``)."""
    parser.add_argument(
        "--seeds", type=parse_seeds, default=None, help="A-B or A,B,... (default: 8 covering every lobe)"
    )
    parser.add_argument(
        "--durations", type=_parse_durations, default=None, help="S (all) or S,... (one per seed)"
    )
    parser.add_argument("--json", default=None, metavar="FILE", help="write the figures here")
    parser.add_argument("--no-external", action="store_true", help="skip the external-surface procedure")
    parser.add_argument("--width", type=int, default=256, help="rendered image size, px (square)")
    parser.add_argument(
        "--generations", type=int, default=7, help="airway tree generations (fewer: a quick smoke run)"
    )
    parser.add_argument(
        "--filter-seeds",
        type=_positive_int,
        default=1,
        metavar="N",
        help="run the map rows with N filter seeds per procedure and report their mean (a particle "
        "filter's figures on one procedure vary with its random draws)",
    )


def run(args: argparse.Namespace) -> int:
    return main(
        args.seeds,
        args.durations,
        args.json,
        not args.no_external,
        args.width,
        args.generations,
        args.filter_seeds,
    )


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(prog="bench navigation", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
