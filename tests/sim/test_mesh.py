import json

import numpy as np
import pytest
import trimesh

from shared.errors import ConfigError
from sim.mesh import load_centreline, load_surface, tree_sdf


def test_the_procedural_surface_is_one_watertight_wall(small_mesh):
    mesh = trimesh.Trimesh(small_mesh.vertices, small_mesh.faces, process=False)
    assert mesh.is_watertight
    assert len(mesh.split(only_watertight=False)) == 1  # no internal walls, no loose pieces
    assert mesh.euler_number == 2  # a sphere's topology: one closed lumen


def test_vertices_carry_airway_coordinates(small_mesh, small_tree):
    assert (small_mesh.branch >= 0).all()
    # Each vertex lies on its own branch's wall, about one radius from the axis.
    for b in small_tree.branches[:5]:
        m = small_mesh.branch == b.id
        assert m.sum() > 100
        assert np.median(np.abs(small_mesh.radius_mm[m] - b.radius_start_mm)) < 0.5 * b.radius_start_mm
    # Normals point into the lumen: a step along them goes inside (negative SDF).
    sample = small_mesh.vertices[::500] + 0.5 * small_mesh.normals[::500]
    assert (tree_sdf(sample, list(small_tree.branches), 1.5) < 0).mean() > 0.95


def test_the_carina_separates_the_children(small_tree):
    b0 = small_tree[0]
    left, right = (small_tree[c] for c in b0.children)
    mid = (left.end + right.end) / 2  # between the children, past the carina: tissue
    assert tree_sdf(mid[None], list(small_tree.branches), 1.5)[0] > 0
    assert tree_sdf(((left.start + left.end) / 2)[None], list(small_tree.branches), 1.5)[0] < 0


def _tube_files(tmp_path):
    tube = trimesh.creation.cylinder(radius=8.0, height=100.0, sections=64)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    tube.apply_translation([50.0, 0, 0])
    tube.export(tmp_path / "tube.stl")
    (tmp_path / "tube.json").write_text(
        json.dumps(
            {"branches": [{"id": 0, "parent": None, "points": [[0, 0, 0], [100, 0, 0]], "radius": 8.0}]}
        )
    )
    return tube


def test_an_external_mesh_loads_with_its_centreline(tmp_path):
    _tube_files(tmp_path)
    mesh = load_surface(tmp_path / "tube.stl", tmp_path / "tube.json")
    assert mesh.tree is not None and len(mesh.tree) == 1
    assert (mesh.branch == 0).all()
    inward = np.einsum("ij,ij->i", mesh.normals, -mesh.vertices * [0, 1, 1])
    assert np.median(inward) > 0


def test_vtk_meshes_load_through_meshio(tmp_path):
    import meshio

    tube = _tube_files(tmp_path)
    meshio.write(tmp_path / "tube.vtk", meshio.Mesh(tube.vertices, [("triangle", tube.faces)]))
    mesh = load_surface(tmp_path / "tube.vtk")
    assert len(mesh.faces) == len(tube.faces) and mesh.tree is None


def test_bad_mesh_inputs_name_the_path(tmp_path):
    with pytest.raises(ConfigError, match="nope.stl"):
        load_surface(tmp_path / "nope.stl")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(ConfigError, match="unsupported"):
        load_surface(tmp_path / "x.txt")
    (tmp_path / "c.json").write_text("{}")
    with pytest.raises(ConfigError, match="c.json"):
        load_centreline(tmp_path / "c.json")


def test_a_centreline_polyline_becomes_chained_segments_whatever_the_id_order(tmp_path):
    # Branch 0 has two segments; the second gets a fresh id (2), after its child branch 1.
    (tmp_path / "c.json").write_text(
        json.dumps(
            {
                "branches": [
                    {"id": 0, "parent": None, "points": [[0, 0, 0], [40, 0, 0], [80, 0, 0]], "radius": 8},
                    {"id": 1, "parent": 0, "points": [[80, 0, 0], [120, 10, 0]], "radius": 5},
                ]
            }
        )
    )
    tree = load_centreline(tmp_path / "c.json")
    assert [b.parent for b in tree.branches] == [None, 2, 0]
    assert [b.generation for b in tree.branches] == [0, 2, 1]
    assert tree[0].children == (2,) and tree[2].children == (1,)
    assert tree.path_to(1) == [0, 2, 1]
