import pytest

from sim.mesh import mesh_from_tree
from sim.tree import AirwayTree, TreeParams, generate_tree


@pytest.fixture(scope="session")
def small_tree() -> AirwayTree:
    return generate_tree(11, TreeParams(generations=4))


@pytest.fixture(scope="session")
def small_mesh(small_tree):
    return mesh_from_tree(small_tree, voxel_mm=0.7)
