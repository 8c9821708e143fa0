"""The observer's map-aided mode: the same joins go to the map-aided estimator, whose answer rides
on every fused state; the route to a target; the flags that set it up."""

import json

import numpy as np
import pytest

from services.observer.__main__ import build_core, build_parser
from services.observer.map_mode import Target, attach_s_mm, route
from shared.airway_map import AirwayMap
from shared.errors import ConfigError
from shared.geometry import R_BODY_CAM
from shared.messages import MapStatus
from sim.tree import generate_tree
from tests.helpers import heading_input, looming_input, vo_input


@pytest.fixture(scope="module")
def airway(tmp_path_factory):
    path = tmp_path_factory.mktemp("map") / "airway.json"
    AirwayMap.from_tree(generate_tree(3)).save(path)
    return path


def _down_the_trachea(n: int, speed_mm_s: float = 10.0):
    """The tip going straight down the trachea (the world's x axis) at 10 fps, as a VO would see it."""
    out = []
    for seq in range(n):
        p = (5.0 + speed_mm_s * seq * 0.1, 0.0, 0.0)
        out += [
            vo_input(seq, p=p, R=R_BODY_CAM),
            heading_input(seq, d_cam=(0.0, 0.0, 1.0)),
            looming_input(seq, speed_mm_s),
        ]
    return out


def _core(airway, *flags):
    return build_core(build_parser().parse_args(["--airway", str(airway), *flags]), clock=lambda: 0.0)


def test_every_fused_state_carries_the_tip_in_the_map_and_it_starts_in_the_trachea(airway):
    core = _core(airway)
    states = [s for m in _down_the_trachea(20) for s in core.update(m, now_s=0.0)]
    assert len(states) == 20 and all(s.map is not None for s in states)
    last = states[-1].map
    assert last.label == "trachea" and last.generation == 0 and last.status is MapStatus.OK
    assert last.confidence > 0.9
    # 1.9 s at 10 mm/s from about 5 mm in: the distance along the trachea follows the insertion.
    assert 10.0 < last.s_mm < 40.0
    np.testing.assert_allclose(last.T_map_cam[:3, :3] @ last.T_map_cam[:3, :3].T, np.eye(3), atol=1e-9)
    assert last.target_distance_mm is None and last.target_path.size == 0


def test_without_a_map_the_fused_state_has_none():
    core = build_core(build_parser().parse_args([]), clock=lambda: 0.0)
    states = [s for m in _down_the_trachea(3) for s in core.update(m, now_s=0.0)]
    assert [s.map for s in states] == [None, None, None]


def test_the_route_to_a_target_is_the_centreline_distance_and_shrinks_as_the_tip_goes_in(airway):
    leaf = max(AirwayMap.load(airway), key=lambda b: b.generation)
    target = leaf.points_mm[-1] + np.array([0.5, 0.0, 0.0])
    core = _core(airway, "--target", ",".join(f"{v:.3f}" for v in target))
    states = [s for m in _down_the_trachea(20) for s in core.update(m, now_s=0.0)]
    first, last = states[0].map, states[-1].map
    assert first.target_path[0] == first.branch_id and first.target_path[-1] == leaf.id
    assert last.target_distance_mm < first.target_distance_mm - 10.0  # 1.9 s at 10 mm/s, straight at it


def test_route_adds_the_branches_between_along_the_centreline():
    airway = AirwayMap.from_tree(generate_tree(3))
    trachea = airway[airway.root]
    child = airway[trachea.children[0]]
    grandchild = airway[child.children[0]]
    target = Target(grandchild.points_mm[-1], grandchild.id, grandchild.length_mm)
    path, distance = route(airway, trachea.id, 0.0, target)
    assert path == [trachea.id, child.id, grandchild.id]
    expected = attach_s_mm(airway, child.id) + attach_s_mm(airway, grandchild.id) + grandchild.length_mm
    assert distance == pytest.approx(expected)
    back, distance_back = route(
        airway, grandchild.id, grandchild.length_mm, Target(trachea.points_mm[0], 0, 0.0)
    )
    assert back == path[::-1] and distance_back == pytest.approx(expected)


def test_the_map_aided_estimate_survives_a_checkpoint(airway):
    original = _core(airway)
    for m in _down_the_trachea(10):
        original.update(m, now_s=0.0)
    resumed = _core(airway)
    resumed.offer_checkpoint(original.snapshot())
    later = _down_the_trachea(14)[30:]
    got = [s for m in later for s in resumed.update(m, now_s=0.0)]
    want = [s for m in later for s in original.update(m, now_s=0.0)]
    assert resumed.resumed and len(got) == len(want) == 4
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.map.T_map_cam, b.map.T_map_cam)
        assert (a.map.branch_id, a.map.confidence) == (b.map.branch_id, b.map.confidence)


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--airway", "/no/airway.json"], "/no/airway.json"),
        (["--target", "1,2,3"], "--target needs --airway"),
        (["--registration", "pairs.json"], "--registration needs --airway"),
        (["--start-view", "face"], "--start-view needs --airway"),
    ],
)
def test_a_bad_map_flag_is_one_configuration_error(flags, says):
    with pytest.raises(ConfigError, match=says):
        build_core(build_parser().parse_args(flags))


def test_the_start_view_flag_sets_the_roll_the_localiser_starts_from(airway):
    """head: the roll known from the standard view; face: half a turn from it; unknown: left open."""
    regs = {}
    for view in ("head", "face", "unknown"):
        core = _core(airway, "--start-view", view)
        core.update(vo_input(0, p=(5.0, 0.0, 0.0), R=R_BODY_CAM), now_s=0.0)
        regs[view] = core.navigator.localiser.registration
    assert regs["head"].roll_known and regs["face"].roll_known and not regs["unknown"].roll_known
    np.testing.assert_allclose(regs["face"].T_map_world[:3, 1], -regs["head"].T_map_world[:3, 1], atol=1e-9)


def test_a_bad_target_or_registration_names_the_flag(airway, tmp_path):
    with pytest.raises(ConfigError, match="--target '1,2': expected X,Y,Z"):
        _core(airway, "--target", "1,2")
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps({"world": [[0, 0, 0], [1, 0, 0]], "map": [[0, 0, 0], [1, 0, 0]]}))
    with pytest.raises(ConfigError, match="at least 3 pairs"):
        _core(airway, "--registration", str(pairs))
