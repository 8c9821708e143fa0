"""The heading benchmark's situations and path truth, on a hand-made tree (pure logic, no rendering)."""

import numpy as np
import pytest

from evaluation.bench_accuracy_perception import _scale_by_radius, at_carina, heading_situation, path_branches
from sim.tree import AirwayTree, Branch


@pytest.fixture
def tree():
    # A trachea 100 mm long along +x (radius 8), splitting into two children (radius 5) at x = 100.
    trachea = Branch(0, None, 0, np.zeros(3), np.array([100.0, 0, 0]), 8.0, 8.0, "trachea", (1, 2))
    right = Branch(1, 0, 1, np.array([100.0, 0, 0]), np.array([140.0, 30, 0]), 5.0, 5.0, "RMB")
    left = Branch(2, 0, 1, np.array([100.0, 0, 0]), np.array([140.0, -30, 0]), 5.0, 5.0, "LMB")
    return AirwayTree((trachea, right, left))


@pytest.mark.parametrize(
    ("branch", "point", "expected"),
    [
        (0, [30.0, 0, 0], "straight"),
        (0, [30.0, 6.0, 0], "near_wall"),  # 2 mm from a wall of radius 8: under 0.35 of it
        (0, [70.0, 0, 0], "approach"),  # 30 mm before the end: within 5 end radii
        (0, [95.0, 0, 0], "carina"),  # 5 mm before the end: within one end radius
        (1, [104.0, 3.0, 0], "entered"),  # 5 mm into the child: within 1.5 start radii
        (1, [124.0, 18.0, 0], "straight"),  # a leaf has no carina to approach
    ],
)
def test_situation_follows_the_tips_place_in_its_branch(tree, branch, point, expected):
    assert heading_situation(tree, branch, np.array(point)) == expected


def test_the_path_at_a_carina_is_the_child_entered_next(tree):
    branches = [0, 0, 0, 0, 2, 2]
    carina = [False, False, True, True, False, False]
    assert path_branches(tree, branches, carina) == [0, 0, 2, 2, 2, 2]


def test_at_the_carina_near_the_wall_is_still_at_the_carina_for_the_path(tree):
    near_the_wall_at_the_end = np.array([95.0, 6.5, 0])  # 5 mm from the end, 1.5 mm from the wall
    assert heading_situation(tree, 0, near_the_wall_at_the_end) == "near_wall"
    assert at_carina(tree, 0, near_the_wall_at_the_end)
    assert not at_carina(tree, 0, np.array([70.0, 6.5, 0]))  # on the approach
    assert not at_carina(tree, 1, np.array([139.0, 29, 0]))  # a leaf's end


def test_a_scope_that_backs_out_of_a_carina_keeps_its_own_branch(tree):
    # At the carina, then back up the trachea: no child is entered, so the path is the trachea's.
    branches = [0, 0, 0, 0]
    assert path_branches(tree, branches, [False, True, True, False]) == branches


def test_a_carina_takes_the_child_entered_next_not_one_visited_before(tree):
    # Into the right child, back out to the carina, then into the left one.
    branches = [0, 1, 1, 0, 0, 2]
    assert path_branches(tree, branches, [True, False, False, True, True, False]) == [1, 1, 1, 2, 2, 2]


def test_the_depth_scale_is_binned_by_the_tips_airway_radius_and_its_spread_is_largest_over_smallest():
    scale = _scale_by_radius([(1.5, 1.4), (2.0, 1.2), (2.4, 1.3), (7.0, 0.9), (9.0, 1.1)])
    by_bin = {tuple(b["radius_mm"]): b for b in scale["bins"]}
    assert by_bin[(0.0, 2.5)]["frames"] == 3 and by_bin[(0.0, 2.5)]["median_ratio"] == 1.3
    assert by_bin[(6.5, None)]["frames"] == 2 and by_bin[(6.5, None)]["median_ratio"] == 1.0
    assert by_bin[(2.5, 4.5)] == {"radius_mm": [2.5, 4.5], "frames": 0, "median_ratio": None}
    assert scale["spread"] == 1.3
    assert _scale_by_radius([]) == {"bins": _scale_by_radius([])["bins"], "spread": None}
