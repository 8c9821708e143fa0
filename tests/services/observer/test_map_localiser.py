"""The map-aided localiser on synthetic measurements made from a known path through a sim tree's map.

The path follows the centreline from just inside the trachea into the right main bronchus (the
wider child), the camera looking along it. The measurements are what the perception would give
there, with seeded noise: the VO's pose (its world is the registration's, in VO units half a mm),
the lumen rays to the child openings ahead, their weights (one over each box's median depth),
their weighted mean as the heading, and the looming
speed. The truth is used to make the inputs and to score, never given to the localiser.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.observer.map_localiser import (
    MapEstimate,
    MapLocaliser,
    MapLocaliserConfig,
    Registration,
    box_size_gain,
    opening_depth_radii,
)
from shared.airway_map import AirwayMap
from shared.geometry import R_BODY_CAM, invert
from sim.trajectory import Route
from sim.tree import generate_tree

FPS = 10.0
SPEED_MM_S = 4.0
VO_UNITS_PER_MM = 0.5
TURN_MM = 5.0  # the camera's turn into a child is spread over twice this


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
    depth = float(opening_depth_radii(c, to_end))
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


def _box_half_angles(airway: AirwayMap, branch: int, p: np.ndarray, targets: list[np.ndarray]) -> np.ndarray:
    """The half-angle of each of :func:`_openings`' targets (its children's, in order): atan(the
    child's radius / the distance), times the gain the config states for this far from the end."""
    b = airway[branch]
    to_end = float(np.linalg.norm(b.end_mm - p)) / b.radii_mm[-1]
    gain = float(box_size_gain(MapLocaliserConfig(), to_end))
    radii = [airway[k].radii_mm[0] for k in b.children] if b.children else [b.radii_mm[-1]]
    # _openings drops a target within 1 mm of the tip, so there may be fewer targets than children.
    pairs = zip(targets, radii, strict=False)
    return np.array([gain * math.atan(r / float(np.linalg.norm(q - p))) for q, r in pairs])


def synthetic_run(
    airway: AirwayMap,
    duration_s: float,
    seed: int = 0,
    child_index: int = 0,
    speed_gain: float = 1.0,
    depth_gain: float = 1.0,
    with_sizes: bool = False,
):
    """(truth T_map_cam per frame, true branch per frame, measurement tuples per frame); the looming
    speed reads ``speed_gain`` times the true speed, the lumens' depths ``depth_gain`` times theirs.
    ``with_sizes``: each tuple also carries the boxes' half-angles (after the VO's inliers, None),
    as the localiser's config models them, with seeded noise."""
    rng = np.random.default_rng(seed)
    reg = Registration.default(airway)
    trachea = airway[airway.root]
    child = trachea.children[child_index]
    # The route: trachea from 5 mm, then the child; arc length along the route.
    s_route = 5.0 + SPEED_MM_S * np.arange(int(duration_s * FPS)) / FPS

    def on_route(s: float) -> tuple[int, float]:
        if s <= trachea.length_mm:
            return trachea.id, s
        c = airway[child]
        axis = (c.end_mm - c.start_mm) / c.length_mm
        entry = float((trachea.end_mm - c.start_mm) @ axis)  # the child starts before the trachea ends
        return child, s - trachea.length_mm + entry

    def point(s: float) -> np.ndarray:
        return np.asarray(airway.point_at(*on_route(s))[0])

    truth, branches, inputs = [], [], []
    for k, s in enumerate(s_route):
        b, s_b = on_route(s)
        p = point(s)
        # The camera looks along the route smoothed over a few mm, so it turns into the child over
        # about two seconds, as a steered tip does, not in one frame.
        R = _frame(point(s + TURN_MM) - point(max(s - TURN_MM, 0.0)))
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
        # The heading's weight is 1 / the box's median depth, which levels off near an opening (the
        # law the localiser's config states, as fitted to the real perception on the sim).
        floor = MapLocaliserConfig().lumen_depth_floor_mm
        depths = [depth_gain * math.hypot(np.linalg.norm(q - p), floor) for q in targets]
        weights = 1.0 / np.array(depths)[: len(rays)]
        d = (weights[:, None] * rays).sum(0) if len(rays) else None
        d = d / np.linalg.norm(d) if d is not None else None
        ids = np.arange(len(rays), dtype=np.int64) + (10 if b != trachea.id else 0)
        speed = speed_gain * SPEED_MM_S * (1 + rng.normal(0.0, 0.05))
        if with_sizes:
            sizes = _box_half_angles(airway, b, p, targets)[: len(rays)] * np.exp(
                rng.normal(0, 0.06, len(rays))
            )
            inputs.append((k / FPS, T_vo, d, rays, ids, weights, speed, None, sizes))
        else:
            inputs.append((k / FPS, T_vo, d, rays, ids, weights, speed))
    return np.array(truth), np.array(branches), inputs


def _run(loc: MapLocaliser, inputs) -> list[MapEstimate]:
    return [loc.update(*x) for x in inputs]


# A step's measurements, after its time, when nothing is measured: no VO, heading, lumens or speed.
_NOTHING = (None, None, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), None)


def _blacked_out(inputs, frames: range) -> list:
    return [(x[0], *_NOTHING) if i in frames else x for i, x in enumerate(inputs)]


def _s_along(airway: AirwayMap, truth: np.ndarray) -> np.ndarray:
    """Each true pose's distance along its branch (mm), as the estimate's ``s_mm`` gives it."""
    return airway.nearest(truth[:, :3, 3])[1]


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


def test_with_the_speed_cue_at_half_the_true_speed_the_lumen_depths_keep_the_place_along_the_trachea(airway):
    """The looming cue is off by 0.5x for whole sequences on the sim; the distance to the carina that
    each lumen's depth gives is what holds the estimate, and without it the estimate falls behind.
    The depths come from the same network, and share its error at about half the speed's in log."""
    truth, _b, inputs = synthetic_run(airway, 12.0, seed=11, speed_gain=0.5, depth_gain=math.sqrt(0.5))

    def final_error(config: MapLocaliserConfig) -> float:
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=12), inputs)
        return float(np.mean(np.linalg.norm(est[-1].position_mm - truth[-1, :3, 3])))

    with_depths = final_error(MapLocaliserConfig())
    without = final_error(MapLocaliserConfig(lumen_depth_power=0.0, jump_per_s=0.0))
    assert with_depths < 6.0, with_depths
    assert without > 2 * with_depths, (without, with_depths)


def test_with_the_speed_cue_at_half_the_true_speed_the_boxes_sizes_keep_the_place_without_depths(airway):
    """The boxes' angular sizes against the map's radii tell how far the openings are without the
    depth network (an option, off by default: see box_size_power): with the looming cue at 0.5x and
    no lumen-depth term, they hold the estimate as
    the tip nears the carina (3 end radii before it: 0.3 to 0.7 mm over seeds 11-17, against 1.3 to
    1.7 mm from the rays' directions alone)."""
    trachea = airway[airway.root]
    duration = (trachea.length_mm - 5.0 - 3.0 * trachea.radii_mm[-1]) / SPEED_MM_S
    truth, _b, inputs = synthetic_run(airway, duration, seed=11, speed_gain=0.5, with_sizes=True)

    def final_error(config: MapLocaliserConfig) -> float:
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=12), inputs)
        return float(np.linalg.norm(est[-1].position_mm - truth[-1, :3, 3]))

    with_sizes = final_error(MapLocaliserConfig(lumen_depth_power=0.0, box_size_power=1.0))
    without = final_error(MapLocaliserConfig(lumen_depth_power=0.0, box_size_power=0.0, jump_per_s=0.0))
    assert with_sizes < 1.2, with_sizes
    assert without > 1.5 * with_sizes, (without, with_sizes)


def test_a_bad_box_size_curve_is_refused():
    with pytest.raises(ValueError, match="box_size_curve"):
        MapLocaliserConfig(box_size_curve=((1.0, 1.2), (0.5, 1.0)))
    with pytest.raises(ValueError, match="box_size_curve"):
        MapLocaliserConfig(box_size_curve=((1.0, 0.0),))


def test_a_particle_goes_into_a_child_where_the_children_start_and_its_place_does_not_jump(airway):
    """A bifurcation's children start before the parent's end (in the sim's tree half a parent
    radius, as in a CT's centreline, where the lumen widens into the carina). A particle crosses
    there, onto the child's start, so a small step moves its centreline point by that step, not
    sideways by the overlap."""
    loc = MapLocaliser(airway, MapLocaliserConfig(n_particles=1), seed=0)
    geo = loc.geo
    trachea = geo.index[airway.root]
    children = set(geo.children[trachea][geo.children[trachea] >= 0].tolist())
    split = geo.split_s[trachea]
    assert split < geo.length[trachea] - 2.0  # the main bronchi start well before the trachea ends
    loc.b, loc.s = np.array([trachea]), np.array([split - 0.2])
    before = geo.at(loc.b, loc.s)[0][0]
    loc.s = np.array([split + 0.2])
    loc._cross_branches(None, geo.tan[geo.offset[trachea]][None])
    assert int(loc.b[0]) in children
    after = geo.at(loc.b, loc.s)[0][0]
    assert np.linalg.norm(after - before) < 0.5, np.linalg.norm(after - before)


def test_a_child_that_starts_further_on_is_not_entered_before_its_start():
    """A map's children need not start at one point (a centreline exported per path, a trifurcation):
    each is entered from its own start, so a particle between the two starts can only go into the
    first, even when the heading points at the other."""
    rows = [
        {"id": 0, "parent": None, "points": [[0, 0, 0], [100, 0, 0]], "radius": 8.0},
        {"id": 1, "parent": 0, "points": [[90, 0, 0], [130, 20, 0]], "radius": 5.0},
        {"id": 2, "parent": 0, "points": [[96, 0, 0], [130, -20, 0]], "radius": 5.0},
    ]
    n = 200
    loc = MapLocaliser(AirwayMap.from_rows(rows), MapLocaliserConfig(n_particles=n), seed=0)
    toward_2 = np.tile(np.array([1.0, -0.5, 0.0]) / math.sqrt(1.25), (n, 1))
    for s, allowed in ((93.0, {1}), (97.0, {1, 2})):
        loc.b, loc.s = np.zeros(n, np.int64), np.full(n, s)
        loc._cross_branches(None, toward_2)
        entered = set(loc.geo.ids[loc.b].tolist())
        assert entered <= allowed, (s, entered)
    assert entered == {1, 2}  # past both starts the heading's child takes most, the floor some


def test_a_cloud_in_a_child_is_reported_in_the_parent_until_past_the_bend_at_the_parents_end():
    """Between where a child starts and its parent's end the airway has not yet divided, so the
    estimate names the parent there, with its distance along the parent; it names the child once
    past the plane bisecting the centreline's bend at the parent's end. That is the branch of the
    nearest point on the route through the branches' ends, which is how the simulator labels its
    truth (``sim.trajectory.Route``), on and off the centreline and on both sides of the bend."""
    tree = generate_tree(7)
    airway = AirwayMap.from_tree(tree)
    n = 50
    loc = MapLocaliser(airway, MapLocaliserConfig(n_particles=n), seed=0)
    geo = loc.geo
    trachea = geo.index[airway.root]
    child = int(geo.children[trachea][0])
    loc.b = np.full(n, child)
    loc.logw = np.full(n, -math.log(n))
    loc.s = np.full(n, 0.5 * geo.entry_s[child])
    short = loc._estimate(0.0, recent=True)
    assert short.branch_id == airway.root
    assert geo.split_s[trachea] < short.s_mm < geo.length[trachea]

    leaf = int(geo.ids[child])
    while tree[leaf].children:
        leaf = tree[leaf].children[0]
    route = Route(tree, leaf)
    vertex_s = route.s[1]  # the trachea's end on the route
    seen = []
    for s in geo.entry_s[child] + np.linspace(-1.5, 3.0, 19):
        centre, tan, _r = geo.at(np.array([child]), np.array([s]))
        side = np.cross(tan[0], [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        for offset in (0.0, 2.0, -2.0):
            point = centre[0] + offset * side
            s_route = route.project(point, vertex_s)
            if abs(s_route - vertex_s) < 0.3:  # the route's own projection is sampled every 0.25 mm
                continue
            truth = int(route.owners[min(len(route.owners) - 1, np.searchsorted(route.s, s_route))])
            loc.s = np.full(n, s)
            loc.o = np.tile(point - centre[0], (n, 1))
            assert loc._estimate(0.0, recent=True).branch_id == truth, (s - geo.entry_s[child], offset)
            seen.append((s - geo.entry_s[child], truth))
    # Both sides of the boundary were tried, and it is not where the child's arc length passes the
    # parent's end (the rule before, which named the child early).
    assert {airway.root, int(geo.ids[child])} <= {t for _d, t in seen}
    assert any(d >= 0.0 and t == airway.root for d, t in seen)


def test_a_lumen_depth_off_its_model_costs_the_same_either_way_in_log(airway):
    """Symmetric in log: a cheaper deeper reading made the estimate run ahead along the airway."""
    loc = MapLocaliser(airway, MapLocaliserConfig(n_particles=3), seed=0)
    loc.log_kappa = np.zeros(3)  # a depth network at its true scale
    predicted = np.array([[30.0], [30.0], [30.0]])
    model = math.hypot(30.0, loc.config.lumen_depth_floor_mm)
    ll = loc._depth_loglik(np.array([model]), predicted)[0]
    deeper = loc._depth_loglik(np.array([2.0 * model]), predicted)[0]
    shallower = loc._depth_loglik(np.array([0.5 * model]), predicted)[0]
    assert ll > deeper
    assert deeper == pytest.approx(shallower)
    # No depth (a heading without weights) says nothing.
    assert loc._depth_loglik(np.array([np.nan]), predicted).tolist() == [0.0, 0.0, 0.0]


def test_a_particle_expects_the_lumen_depths_at_its_own_scale_of_the_depth_network(airway):
    """Seen ~ kappa**lumen_depth_kappa * model: a particle whose kappa says the network reads 0.6x
    fits a depth read at 0.6**0.5 of the model best, and one at the true scale fits the model best."""
    config = MapLocaliserConfig(n_particles=2, lumen_depth_kappa=0.5)
    loc = MapLocaliser(airway, config, seed=0)
    loc.log_kappa = np.array([0.0, math.log(0.6)])
    model = math.hypot(30.0, config.lumen_depth_floor_mm)
    predicted = np.full((2, 1), 30.0)
    at_truth = loc._depth_loglik(np.array([model]), predicted)
    shallow = loc._depth_loglik(np.array([math.sqrt(0.6) * model]), predicted)
    assert at_truth[0] > at_truth[1]
    assert shallow[1] > shallow[0]
    assert shallow[1] == pytest.approx(at_truth[0])


def test_when_the_depth_network_reads_shallow_for_the_speed_and_the_depths_the_estimate_keeps_pace(airway):
    """The looming speed and the lumens' depths come from the same network, so they share its scale
    error (on the sim: the depths' log error about half the speed's). With both reading low, depths
    taken at face value pull the estimate ahead along the trachea; the particle's kappa, scaling the
    depths it expects as well as its speed, holds the place."""
    gain = 0.6
    truth, branches, inputs = synthetic_run(
        airway, 14.0, seed=13, speed_gain=gain, depth_gain=math.sqrt(gain)
    )
    assert (branches == airway.root).all()  # so s_mm is along the trachea, for the estimate and the truth

    def along_error(config: MapLocaliserConfig) -> float:
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=14), inputs)
        ahead = np.array([e.s_mm for e in est]) - _s_along(airway, truth)
        return float(np.mean(ahead[-60:]))

    coupled = along_error(MapLocaliserConfig())
    face_value = along_error(MapLocaliserConfig(lumen_depth_kappa=0.0))
    assert abs(coupled) < 2.5, coupled
    assert face_value > abs(coupled) + 1.0, (face_value, coupled)


def test_without_a_looming_cue_for_seconds_the_particles_go_on_at_its_recent_pace(airway):
    """The cue goes missing for seconds at a time (seen: a third of some procedures' frames), and the
    last one before a gap can be far off (seen on 322: 0.4 mm/s at 4.5). The cue's recent mean, not
    that last reading, carries the particles through the gap."""
    truth, branches, inputs = synthetic_run(airway, 16.0, seed=15)
    assert (branches == airway.root).all()  # so s_mm is along the trachea, for the estimate and the truth
    gap = range(80, 120)  # 4 s without a cue, after one that read a tenth of the speed
    inputs = [
        (*x[:6], 0.1 * SPEED_MM_S if k == gap[0] - 1 else None if k in gap else x[6])
        for k, x in enumerate(inputs)
    ]

    def worst_lag_in_gap(config: MapLocaliserConfig) -> float:
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=16), inputs)
        lag = _s_along(airway, truth) - np.array([e.s_mm for e in est])
        return float(lag[gap.start : gap.stop].max())

    remembered = worst_lag_in_gap(MapLocaliserConfig())
    last_reading = worst_lag_in_gap(MapLocaliserConfig(speed_memory_s=0.0))
    assert last_reading > 5.0, last_reading  # the particles kept the last reading's pace
    assert remembered < 0.7 * last_reading, (remembered, last_reading)


def test_when_the_detector_sees_one_of_two_openings_the_estimate_holds(airway):
    """The heading is the weighted mean of the rays that were measured, so it is predicted from the
    openings those rays are read as ("matched"). Predicted as the mean of every opening ("mix"), a
    missed opening pulls the particles' cameras half the angle between the two toward it (seen on
    bench navigation's procedure 304: 25 to 35 degrees at the first carina); with only one of two
    openings ever detected, that loses the trachea's end."""
    trachea = airway[airway.root]
    duration = (trachea.length_mm - 5.0) / SPEED_MM_S + 2.0
    truth, _b, inputs = synthetic_run(airway, duration, seed=21)
    one = []
    for t, T_vo, d, rays, ids, weights, speed in inputs:
        if len(rays) >= 2:  # the detector misses the second opening; the heading is the first alone
            rays, ids, weights, d = rays[:1], ids[:1], weights[:1], rays[0]
        one.append((t, T_vo, d, rays, ids, weights, speed))

    def error_mm(heading_model: str) -> float:
        config = MapLocaliserConfig(heading_model=heading_model)
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=22), one)
        pos = np.array([e.position_mm for e in est[-60:]])
        return float(np.mean(np.linalg.norm(pos - truth[-60:, :3, 3], axis=1)))

    matched = error_mm("matched")
    # 2.9 to 4.8 mm over seeds 1-3 and 21 at the shipped lumen-depth weight (2.6 to 3.1 at twice
    # it, which these noiseless depths favour); "mix" 30 to 36 mm.
    assert matched < 5.0, matched
    assert error_mm("mix") > 3 * matched


def test_an_unknown_heading_model_is_refused():
    with pytest.raises(ValueError, match="heading_model"):
        MapLocaliserConfig(heading_model="mean")


def test_a_vo_that_jumps_on_a_reinitialisation_does_not_turn_the_estimate(airway):
    """The VO loses track for three frames and comes back turned 25 degrees (seen on the sim); the
    particles hold their cameras across the gap instead of taking the jump."""
    truth, _b, inputs = synthetic_run(airway, 8.0, seed=13)
    jump = Rotation.from_rotvec([0.0, 0.0, math.radians(25.0)]).as_matrix()
    out = []
    for i, x in enumerate(inputs):
        T_vo = x[1]
        if 40 <= i < 43:
            T_vo = None
        elif i >= 43:
            T_vo = T_vo.copy()
            T_vo[:3, :3] = jump @ T_vo[:3, :3]
        out.append((x[0], T_vo, *x[2:]))
    est = _run(MapLocaliser(airway, registration=_known_roll(airway), seed=14), out)
    R_err = [e.T_map_cam[:3, :3].T @ t[:3, :3] for e, t in zip(est, truth, strict=True)]
    deg = [math.degrees(Rotation.from_matrix(R).magnitude()) for R in R_err]
    assert max(deg[43:]) < 8.0, max(deg[43:])


def test_a_vo_whose_rotation_drifts_is_brought_back_by_the_heading(airway):
    """The VO's orientation drifts 3 degrees a second about the image's x axis; turning a few particles
    toward the measured heading keeps the estimate's camera within a few degrees of the truth, where
    without it the error grows with the drift (about 10 degrees after 12 s)."""
    truth, _b, inputs = synthetic_run(airway, 12.0, seed=15)
    out = []
    for x in inputs:
        T_vo = x[1].copy()
        T_vo[:3, :3] = T_vo[:3, :3] @ Rotation.from_rotvec([math.radians(3.0) * x[0], 0.0, 0.0]).as_matrix()
        out.append((x[0], T_vo, *x[2:]))

    def final_error_deg(config: MapLocaliserConfig) -> float:
        est = _run(MapLocaliser(airway, config, registration=_known_roll(airway), seed=16), out)
        R = est[-1].T_map_cam[:3, :3].T @ truth[-1, :3, :3]
        return math.degrees(Rotation.from_matrix(R).magnitude())

    with_resets = final_error_deg(MapLocaliserConfig())
    assert with_resets < 5.0
    assert final_error_deg(MapLocaliserConfig(heading_reset_per_s=0.0)) > 2 * with_resets


def test_a_vo_step_on_few_inliers_turns_particles_toward_the_heading_as_a_gap_does(airway):
    """Before the VO loses track it can turn where the scope does not, on few RANSAC inliers (seen on
    bench navigation's procedure 304: 15 degrees of false turn in 0.8 s at 15 to 60 inliers, at the
    first carina, which sent the cloud into the wrong main bronchus). A step with fewer than
    ``vo_weak_inliers`` inliers turns as many particles toward the measured heading as the step after
    a gap; a well-supported step turns only the few of the steady rate."""
    _truth, _b, inputs = synthetic_run(airway, 3.0, seed=17)

    def turned_share(inliers: int) -> float:
        loc = MapLocaliser(airway, registration=_known_roll(airway), seed=18)
        for x in inputs[:20]:
            loc.update(*x, 200)
        # The next frame's heading, 8 degrees off what the particles expect, about the image's x axis.
        t, T_vo, d, rays, ids, weights, speed = inputs[20]
        d_off = Rotation.from_rotvec([math.radians(8.0), 0.0, 0.0]).apply(d)
        seen = []
        loc._turn_toward_heading = lambda d_, share, max_rad: seen.append(share)  # noqa: SLF001
        loc.update(t, T_vo, d_off, rays, ids, weights, speed, inliers)
        return seen[0]

    config = MapLocaliserConfig()
    assert turned_share(config.vo_weak_inliers - 1) == config.heading_reset_after_gap
    assert turned_share(200) == pytest.approx(config.heading_reset_per_s / FPS)


def test_with_an_unknown_start_view_the_roll_is_open_and_the_estimate_stays_on_the_trachea(airway):
    loc = MapLocaliser(airway, MapLocaliserConfig(start_view="unknown"), seed=3)
    assert not loc.registration.roll_known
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
    inputs = _blacked_out(inputs, range(50, 80))  # 3 s with nothing measured
    est = _run(MapLocaliser(airway, registration=_known_roll(airway), seed=5), inputs)
    err = np.linalg.norm(np.array([e.position_mm for e in est]) - truth[:, :3, 3], axis=1)
    assert est[75].status == "lost"  # nothing for 2.5 s
    back = [i for i in range(80, len(est)) if err[i] < 5.0 and all(err[i : i + 5] < 5.0)]
    assert back and (back[0] - 80) / FPS <= 3.0
    assert est[-1].status in ("ok", "ambiguous")


@pytest.mark.parametrize("seed", [0, 1])
def test_after_a_blackout_into_the_sharper_child_it_comes_back_if_the_cameras_turn(airway, seed):
    """The scope goes on into the left main bronchus unseen, its camera taking all of the airway's
    turn within 10 mm. With no VO the cloud's cameras must turn as their airway does; held at the
    trachea's axis, the particles that went the right way look tens of degrees off the view and
    never win it back. (The default share is fitted to the simulator's camera, which takes about
    half; bench navigation measures it.)"""
    trachea = airway[airway.root]
    truth, branches, inputs = synthetic_run(airway, (trachea.length_mm - 5.0) / SPEED_MM_S + 6.0, 4, 1)
    start = int((trachea.length_mm - 11.0) / SPEED_MM_S * FPS)  # 6 mm before the trachea's end
    end = start + 30  # 3 s later, 6 mm into the child
    assert branches[end] == trachea.children[1]
    inputs = _blacked_out(inputs, range(start, end))
    back_after = {}
    for share in (0.0, 1.0):
        config = dataclasses.replace(MapLocaliserConfig(), blind_turn_share=share)
        est = _run(MapLocaliser(airway, config=config, registration=_known_roll(airway), seed=seed), inputs)
        err = np.linalg.norm(np.array([e.position_mm for e in est]) - truth[:, :3, 3], axis=1)
        on = (err < 5.0) & (np.array([e.branch_id for e in est]) == branches)
        back = [i for i in range(end, len(est) - 5) if on[i : i + 5].all()]
        back_after[share] = (back[0] - end) / FPS if back else None
    assert back_after[0.0] is None
    assert back_after[1.0] is not None and back_after[1.0] <= 3.0


def test_a_blind_particle_crossing_into_a_child_turns_its_camera_by_the_share_of_the_bend(airway):
    def blind_second_from_the_trachea_end(config):
        """(localiser after 1 s blind going on at SPEED_MM_S from 1 mm before the trachea's end,
        the cameras' axes before, the centreline's tangents before)."""
        loc = MapLocaliser(airway, config=config, registration=_known_roll(airway), seed=3)
        loc.s[:] = loc.geo.length[loc.b] - 1.0
        loc.v[:] = SPEED_MM_S
        _c, tan, _r = loc.geo.at(loc.b, loc.s)
        axis = loc._R_map_cam()[:, :, 2].copy()
        loc.update(0.0, *_NOTHING)
        loc.update(1.0, *_NOTHING)
        return loc, axis, tan

    config = dataclasses.replace(MapLocaliserConfig(), rot_walk_blind_rad=0.0)  # no walk: the turn alone
    loc, axis_before, tan_trachea = blind_second_from_the_trachea_end(config)
    went = loc.b == loc.geo.index[airway[airway.root].children[1]]  # into the LMB
    assert went.sum() > 20
    _c, tan_child, _r = loc.geo.at(loc.b[went], loc.s[went])
    bend = np.degrees(np.arccos(np.einsum("ij,ij->i", tan_trachea[went], tan_child)))
    turned = np.degrees(np.arccos(np.einsum("ij,ij->i", axis_before[went], loc._R_map_cam()[went][:, :, 2])))
    assert np.median(bend) > 25.0  # the LMB leaves the trachea at tens of degrees
    assert np.abs(turned - config.blind_turn_share * bend).max() < 2.0
    held = dataclasses.replace(config, blind_turn_share=0.0)
    loc, axis_before, _tan = blind_second_from_the_trachea_end(held)
    assert np.allclose(loc._R_map_cam()[:, :, 2], axis_before)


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
        (0.0, *_NOTHING),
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


def test_the_start_view_sets_the_roll_from_the_patients_right(airway):
    """Head view: the image's right (world y) is the patient's right and its down (world z) posterior;
    the face view is that turned half a turn; unknown leaves the roll open."""
    tan = Registration.default(airway).T_map_world[:3, 0]
    right = airway.patient_right()
    right = right - (right @ tan) * tan
    right /= np.linalg.norm(right)
    head = Registration.default(airway, view="head")
    assert head.roll_known and head.roll_sigma_rad == pytest.approx(0.35)
    np.testing.assert_allclose(head.T_map_world[:3, 1], right, atol=1e-9)
    np.testing.assert_allclose(head.T_map_world[:3, 2], np.cross(tan, right), atol=1e-9)
    face = Registration.default(airway, view="face")
    np.testing.assert_allclose(face.T_map_world[:3, 1], -right, atol=1e-9)
    assert not Registration.default(airway, view="unknown").roll_known
    with pytest.raises(ValueError, match="view"):
        Registration.default(airway, view="sideways")


def test_the_patient_right_comes_from_the_frame_or_else_the_main_bronchi(airway):
    np.testing.assert_allclose(airway.patient_right(), [0.0, 1.0, 0.0])  # the sim frame: RMB toward +y
    unnamed = AirwayMap(airway.branches, frame="XYZ", source="test")  # a frame that names no directions
    rmb, lmb = airway.by_label("RMB"), airway.by_label("LMB")
    expected = (rmb.end_mm - lmb.end_mm) / np.linalg.norm(rmb.end_mm - lmb.end_mm)
    np.testing.assert_allclose(unnamed.patient_right(), expected)


def test_the_config_has_a_particle_count_the_filter_runs_with(airway):
    loc = MapLocaliser(airway, MapLocaliserConfig(n_particles=100), seed=10)
    e = loc.update(0.0, *_NOTHING)
    assert len(loc.s) == 100
    assert e.n_eff == pytest.approx(100.0)


def test_an_opening_is_seen_deeper_into_its_child_the_nearer_the_carina():
    c = MapLocaliserConfig()
    near_to_far = opening_depth_radii(c, np.array([0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 20.0]))
    assert np.all(np.diff(near_to_far) <= 0) and near_to_far[0] > 3 * near_to_far[-1]
    assert near_to_far[0] == near_to_far[1] and near_to_far[-2] == near_to_far[-1]  # held at the ends
    (x0, d0), (x1, d1) = c.child_depth_curve[:2]
    assert opening_depth_radii(c, (x0 + x1) / 2) == pytest.approx((d0 + d1) / 2)  # linear between knots
    for bad in (((1.0, 2.0), (1.0, 1.0)), ((1.0, -1.0),), ()):
        with pytest.raises(ValueError, match="child_depth_curve"):
            dataclasses.replace(c, child_depth_curve=bad)
