"""The airway map beside a sim sequence, and external surfaces in legacy VTK POLYDATA (3D Slicer's)."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from shared.airway_map import AirwayMap
from sim.mesh import load_surface, mesh_from_tree
from sim.outputs import write_sequence
from sim.simulation import SimConfig
from sim.tree import TreeParams, generate_tree
from tests.helpers import LegacyVtkWriter, run_cli, symmetric_bifurcation


def write_slicer_model(path, vertices, faces):
    """A model as 3D Slicer 5 writes it: legacy VTK 5.1, binary, POLYDATA, offsets and connectivity,
    with METADATA and point normals."""
    w = LegacyVtkWriter(binary=True, version="5.1", title="vtk output")
    w.line(f"POINTS {len(vertices)} float").data(vertices, "float")
    w.line("METADATA").line("INFORMATION 0").line("")
    w.cells("POLYGONS", np.asarray(faces).tolist(), "offsets")
    w.line(f"POINT_DATA {len(vertices)}").line("NORMALS Normals float")
    w.data(np.tile([0.0, 0.0, 1.0], len(vertices)), "float")
    w.write(path)


def test_load_surface_reads_a_binary_legacy_polydata_file_as_the_same_stl_loads(tmp_path):
    tube = trimesh.creation.cylinder(radius=8.0, height=100.0, sections=64)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    tube.apply_translation([50.0, 0, 0])
    tube.export(tmp_path / "tube.stl")
    write_slicer_model(tmp_path / "tube.vtk", tube.vertices, tube.faces)
    (tmp_path / "tube.json").write_text(
        json.dumps({"branches": [{"id": 0, "parent": None, "points": [[0, 0, 0], [100, 0, 0]], "radius": 8}]})
    )
    vtk = load_surface(tmp_path / "tube.vtk", tmp_path / "tube.json")
    stl = load_surface(tmp_path / "tube.stl", tmp_path / "tube.json")
    assert len(vtk.faces) == len(stl.faces) == len(tube.faces)
    assert np.allclose(np.sort(vtk.vertices, axis=0), np.sort(stl.vertices, axis=0), atol=1e-4)
    assert vtk.tree is not None and (vtk.branch == 0).all()
    inward = np.einsum("ij,ij->i", vtk.normals, -vtk.vertices * [0, 1, 1])
    assert np.median(inward) > 0


def test_sim_sequence_writes_the_trees_map_and_nothing_from_the_flight(tmp_path):
    base = SimConfig(seed=4, duration_s=0.4, fps=5, width=48, height=48, voxel_mm=0.8)
    base = dataclasses.replace(base, tree=TreeParams(generations=3))
    write_sequence(base, tmp_path / "a", progress=False)
    write_sequence(
        dataclasses.replace(base, duration_s=0.8, breathing_mm=5.0), tmp_path / "b", progress=False
    )
    # Another fly-through (longer, breathing) of the same airway: the very same map.
    assert (tmp_path / "a" / "airway.json").read_bytes() == (tmp_path / "b" / "airway.json").read_bytes()
    airway = AirwayMap.load(tmp_path / "a" / "airway.json")
    tree = generate_tree(4, TreeParams(generations=3))
    assert airway.frame == "sim" and airway.source.endswith("airway.json") and len(airway) == len(tree)
    for b, m in zip(tree.branches, airway, strict=True):
        assert np.array_equal(m.points_mm, [b.start, b.end]) and m.lobe == b.lobe
    assert airway.surface is not None and len(airway.surface[1]) > 1000
    doc = json.loads((tmp_path / "a" / "airway.json").read_text())
    assert set(doc) == {"schema", "units", "frame", "branches", "surface"}
    assert set(doc["branches"][0]) == {"id", "parent", "label", "lobe", "generation", "points", "radii"}


@pytest.fixture(scope="module")
def external_airway(tmp_path_factory):
    """A bifurcation's surface as a Slicer model (.vtk) and its centreline JSON, in the sim's frame."""
    folder = tmp_path_factory.mktemp("external")
    tree = symmetric_bifurcation()
    mesh = mesh_from_tree(tree, voxel_mm=0.8)
    write_slicer_model(folder / "airway.vtk", mesh.vertices, mesh.faces)
    rows = [
        {"id": b.id, "parent": b.parent, "points": [b.start.tolist(), b.end.tolist()], "radius": 4.0}
        for b in tree.branches
    ]
    (folder / "centreline.json").write_text(json.dumps({"frame": "sim", "branches": rows}))
    return folder, tree, mesh


def test_sim_sequence_on_a_binary_vtk_model_writes_the_map_of_its_centreline(external_airway, tmp_path):
    folder, tree, mesh = external_airway
    out = tmp_path / "seq"
    result = run_cli(
        "sim",
        "sequence",
        "--mesh",
        str(folder / "airway.vtk"),
        "--centreline",
        str(folder / "centreline.json"),
        "--duration",
        "0.6",
        "--fps",
        "5",
        "--size",
        "48x48",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    assert len(list((out / "frames").glob("*.png"))) == 3
    airway = AirwayMap.load(out / "airway.json")
    assert airway.frame == "sim" and len(airway) == 3
    assert airway.source.endswith("airway.json")
    assert [airway.by_label(x).id for x in ("trachea", "RMB", "LMB")] == [0, 2, 1]  # RMB toward +y
    assert len(airway.surface[1]) == pytest.approx(len(mesh.faces), rel=0.01)
    # The radii are measured on the surface (8 and 6 mm), not the file's rough 4 mm.
    for b, m in zip(tree.branches, airway, strict=True):
        middle = m.radii_mm[len(m.radii_mm) // 4 : 3 * len(m.radii_mm) // 4]
        assert np.median(middle) == pytest.approx(b.radius_start_mm, rel=0.08)
