"""The map-aided localiser on synthetic measurements made from a known path through a sim tree's map.

The path follows the centreline from just inside the trachea into the right main bronchus (the
wider child), the camera looking along it. The measurements are what the perception would give
there, with seeded noise: the VO's pose (its world is the registration's, in VO units half a mm),
the lumen rays to the child openings ahead, their weighted mean as the heading, and the looming
speed. The truth is used to make the inputs and to score, never given to the localiser.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.observer.map_localiser import (
    MapEstimate,
    MapLocaliser,
    MapLocaliserConfig,
    Registration,
)
from shared.airway_map import AirwayMap
from shared.geometry import R_BODY_CAM, invert
from sim.tree import generate_tree

FPS = 10.0
SPEED_MM_S = 4.0
VO_UNITS_PER_MM = 0.5


@pytest.fixture(scope="module")
def airway() -> AirwayMap:
    return AirwayMap.from_tree(generate_tree(7))


def _frame(x_cam: np.ndarray) -> np.ndarray:
    """A camera rotation whose z axis is ``x_cam`` (the body's forward axis), roll fixed by world z."""
    z = x_cam / np.linalg.norm(x_cam)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = helper - (helper @ z) * z  # camera y (down) toward world +z, as R_BODY_CAM has it at the start
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def _openings(airway: AirwayMap, branch: int, p: np.ndarray) -> list[np.ndarray]:
    """Points the lumens' rays aim at: each child's centreline some radii in, deeper when nearer
    (the law the localiser's config states, as fitted to the real perception on the sim)."""
    c = MapLocaliserConfig()
    parent = airway[branch]
    to_end = float(np.linalg.norm(parent.end_mm - p)) / parent.radii_mm[-1]
    x = np.clip((to_end - c.depth_near_radii) / (c.depth_far_radii - c.depth_near_radii), 0, 1)
    depth = c.child_depth_radii + x * (c.child_depth_far_radii - c.child_depth_radii)
    out = []
    for k in parent.children:
        child = airway[k]
        axis = (child.end_mm - child.start_mm) / child.length_mm
        entry = float((parent.end_mm - child.start_mm) @ axis)
        pt, _t, _r = airway.point_at(k, entry + depth * child.radii_mm[0])
        out.append(pt)
    if not out:
        out.append(airway[branch].end_mm)
    return [q for q in out if np.linalg.norm(q - p) > 1.0]


def synthetic_run(airway: AirwayMap, duration_s: float, seed: int = 0, child_index: int = 0):
    """(truth T_map_cam per frame, true branch per frame, measurement tuples per frame)."""
    rng = np.random.default_rng(seed)
    reg = Registration.default(airway)
    trachea = airway[airway.root]
    child = trachea.children[child_index]
    # The route: trachea from 5 mm, then the child; arc length along the route.
    s_route = 5.0 + SPEED_MM_S * np.arange(int(duration_s * FPS)) / FPS
    truth, branches, inputs = [], [], []
    for k, s in enumerate(s_route):
        if s <= trachea.length_mm:
            b, s_b = trachea.id, s
        else:
            c = airway[child]
            axis = (c.end_mm - c.start_mm) / c.length_mm
            entry = float((trachea.end_mm - c.start_mm) @ axis)  # the child starts before the trachea ends
            b, s_b = child, s - trachea.length_mm + entry
        p, tan, _r = airway.point_at(b, s_b)
        R = _frame(np.asarray(tan))
        if k == 0:
            R = reg.T_map_world[:3, :3] @ R_BODY_CAM  # the start: looking down the trachea, roll 0
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        truth.append(T)
        branches.append(b)
        T_world_cam = invert(reg.T_map_world) @ T
        T_vo = T_world_cam.copy()
        T_vo[:3, 3] *= VO_UNITS_PER_MM
        targets = _openings(airway, b, p)
        rays = []
        for q in targets:
            r = R.T @ (q - p)
            r = r / np.linalg.norm(r) + rng.normal(0.0, 0.02, 3)
            rays.append(r / np.linalg.norm(r))
        rays = np.array(rays).reshape(-1, 3)
        rays = rays[rays[:, 2] > 0.05]
        weights = np.array([1.0 / np.linalg.norm(q - p) for q in targets])[: len(rays)]
        d = (weights[:, None] * rays).sum(0) if len(rays) else None
        d = d / np.linalg.norm(d) if d is not None else None
        ids = np.arange(len(rays), dtype=np.int64) + (10 if b != trachea.id else 0)
        speed = SPEED_MM_S * (1 + rng.normal(0.0, 0.05))
        inputs.append((k / FPS, T_vo, d, rays, ids, weights, speed))
    return np.array(truth), np.array(branches), inputs


def _run(loc: MapLocaliser, inputs) -> list[MapEstimate]:
    return [loc.update(*x) for x in inputs]


def _known_roll(airway: AirwayMap) -> Registration:
    reg = Registration.default(airway)
    return Registration(reg.T_map_world, roll_known=True, source="test")


def test_following_the_trachea_keeps_the_position_within_a_few_mm(airway):
    truth, branches, inputs = synthetic_run(airway, 8.0)
    est = _run(MapLocaliser(airway, registration=_known_roll(airway), seed=1), inputs)
    err = np.linalg.norm(np.array([e.position_mm for e in est]) - truth[:, :3, 3], axis=1)
    assert err.max() < 4.0
    assert err.mean() < 2.0
    assert all(e.branch_id == airway.root for e in est)


def test_at_the_carina_the_particles_go_into_the_child_whose_lumen_the_heading_follows(airway):
    trachea = airway[airway.root]
    duration = (trachea.length_mm - 5.0) / SPEED_MM_S + 4.0
    for child_index in (0, 1):
        truth, branches, inputs = synthetic_run(airway, duration, child_index=child_index)
        est = _run(MapLocaliser(airway, registration=_known_roll(airway), seed=2), inputs)
        child = trachea.children[child_index]
        last = est[-10:]
        assert all(e.branch_id == child for e in last), [e.branch_id for e in last]
        assert np.mean([e.confidence for e in last]) > 0.7
        err = np.linalg.norm(np.array([e.position_mm for e in last]) - truth[-10:, :3, 3], axis=1)
        assert err.max() < 6.0


def test_with_the_default_registration_the_roll_is_open_and_the_estimate_stays_on_the_trachea(airway):
    loc = MapLocaliser(airway, seed=3)
    R_rel = np.einsum("ji,njk->nik", loc.registration.T_map_world[:3, :3], loc.R)
    roll = np.arctan2(R_rel[:, 2, 1], R_rel[:, 1, 1])
    # The particles' roll covers the circle: each quarter holds a fair share.
    counts = np.histogram(roll, bins=4, range=(-math.pi, math.pi))[0]
    assert counts.min() > 0.15 * len(roll)
    truth, _b, inputs = synthetic_run(airway, 6.0)
    est = _run(loc, inputs)
    err = np.linalg.norm(np.array([e.position_mm for e in est]) - truth[:, :3, 3], axis=1)
    assert err.max() < 5.0


def test_after_a_three_second_blackout_it_comes_back_within_three_seconds(airway):
    truth, _b, inputs = synthetic_run(airway, 14.0, seed=4)
    blind = range(50, 80)  # 3 s with nothing measured
    inputs = [
        (x[0], None, None, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), None) if i in blind else x
        for i, x in enumerate(inputs)
    ]
    est = _run(MapLocaliser(airway, registration=_known_roll(airway), seed=5), inputs)
    err = np.linalg.norm(np.array([e.position_mm for e in est]) - truth[:, :3, 3], axis=1)
    assert est[75].status == "lost"  # nothing for 2.5 s
    back = [i for i in range(80, len(est)) if err[i] < 5.0 and all(err[i : i + 5] < 5.0)]
    assert back and (back[0] - 80) / FPS <= 3.0
    assert est[-1].status in ("ok", "ambiguous")


def test_a_state_dict_round_trip_gives_identical_next_estimates(airway):
    _t, _b, inputs = synthetic_run(airway, 4.0, seed=6)
    a = MapLocaliser(airway, seed=7)
    _run(a, inputs[:20])
    state = json.loads(json.dumps(a.state_dict()))  # JSON-friendly, and survives the trip
    b = MapLocaliser.from_state_dict(airway, state)
    for x in inputs[20:30]:
        ea, eb = a.update(*x), b.update(*x)
        np.testing.assert_array_equal(ea.T_map_cam, eb.T_map_cam)
        assert (ea.branch_id, ea.confidence, ea.top3) == (eb.branch_id, eb.confidence, eb.top3)


def test_bad_inputs_do_not_crash_and_give_finite_estimates(airway):
    loc = MapLocaliser(airway, seed=8)
    nan4 = np.full((4, 4), np.nan)
    bad = [
        (0.0, None, None, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), None),
        (0.1, nan4, np.array([np.nan, 0, 1.0]), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.nan),
        (0.2, np.eye(4), np.zeros(3), np.zeros((2, 3)), np.array([1, 2]), np.array([1.0, 1.0]), math.inf),
        (
            0.3,
            np.eye(4),
            np.array([0, 0, -1.0]),
            np.array([[0, 0, -1.0]]),
            np.array([1, 2, 3]),
            np.zeros(0),
            1e9,
        ),
        (
            float("nan"),
            None,
            np.array([0, 0, 1.0]),
            np.full((1, 3), np.nan),
            np.array([1]),
            np.array([np.nan]),
            2.0,
        ),
        (0.1, None, None, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), -3.0),  # time going back
        (
            100.0,
            np.eye(4),
            np.array([0, 0, 1.0]),
            np.array([[0, 0, 1.0]]),
            np.array([5]),
            np.array([1.0]),
            3.0,
        ),
    ]
    for x in bad:
        e = loc.update(*x)
        assert np.isfinite(e.T_map_cam).all()
        assert 0.0 <= e.confidence <= 1.0
        assert e.status in ("ok", "ambiguous", "lost")


def test_point_pairs_give_back_a_known_rigid_registration():
    rng = np.random.default_rng(9)
    angle = 0.7
    R = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1.0]])
    t = np.array([10.0, -5.0, 3.0])
    world = rng.normal(0, 30, (5, 3))
    reg = Registration.from_point_pairs(world, world @ R.T + t)
    np.testing.assert_allclose(reg.T_map_world[:3, :3], R, atol=1e-9)
    np.testing.assert_allclose(reg.T_map_world[:3, 3], t, atol=1e-9)
    assert reg.roll_known
    with pytest.raises(ValueError):
        Registration.from_point_pairs(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        Registration.from_point_pairs(world[:2], world[:2])


def test_the_default_registration_puts_the_world_origin_just_inside_the_trachea(airway):
    reg = Registration.default(airway, entry_mm=5.0)
    trachea = airway[airway.root]
    p, tan, _r = airway.point_at(trachea.id, 5.0)
    np.testing.assert_allclose(reg.T_map_world[:3, 3], p)
    np.testing.assert_allclose(reg.T_map_world[:3, 0], tan / np.linalg.norm(tan))
    assert not reg.roll_known


def test_the_config_has_a_particle_count_the_filter_runs_with(airway):
    loc = MapLocaliser(airway, MapLocaliserConfig(n_particles=100), seed=10)
    e = loc.update(0.0, None, None, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), None)
    assert len(loc.s) == 100
    assert e.n_eff == pytest.approx(100.0)
