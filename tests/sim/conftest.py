import numpy as np
import pytest

from sim.mesh import mesh_from_tree
from sim.tree import AirwayTree, TreeParams, generate_tree


@pytest.fixture(scope="session")
def small_tree() -> AirwayTree:
    return generate_tree(11, TreeParams(generations=4))


@pytest.fixture(scope="session")
def small_mesh(small_tree):
    return mesh_from_tree(small_tree, voxel_mm=0.7)


def straight_tube(radius=8.0, length=120.0) -> AirwayTree:
    return AirwayTree.from_segments([(np.zeros(3), np.array([length, 0, 0]), radius, radius, None)])


def symmetric_bifurcation(radius=8.0, child_radius=6.0, angle_deg=35.0) -> AirwayTree:
    a = np.radians(angle_deg)
    carina = np.array([60.0, 0, 0])
    left = carina + 50 * np.array([np.cos(a), -np.sin(a), 0])  # camera x is world y: -y is image left
    right = carina + 50 * np.array([np.cos(a), np.sin(a), 0])
    return AirwayTree.from_segments(
        [
            (np.zeros(3), carina, radius, radius, None),
            (carina - [3, 0, 0], left, child_radius, child_radius, 0),
            (carina - [3, 0, 0], right, child_radius, child_radius, 0),
        ]
    )
