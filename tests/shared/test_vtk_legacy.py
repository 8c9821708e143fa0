"""The legacy VTK POLYDATA reader, on files written here byte by byte per the legacy format."""

from __future__ import annotations

import numpy as np
import pytest

from shared import vtk_legacy
from shared.vtk_legacy import VtkError
from tests.helpers import LegacyVtkWriter


def square_pyramid():
    """Five points; four triangles and one quad (the base)."""
    points = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 5, 7.25]], float)
    tris = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    quad = [0, 3, 2, 1]
    return points, tris, quad


def write_pyramid(path, binary: bool, point_type: str = "float", layout: str = "classic"):
    points, tris, quad = square_pyramid()
    w = LegacyVtkWriter(binary, "5.1" if layout == "offsets" else "4.2")
    w.line("FIELD FieldData 1").line("TimeValue 1 1 double").data([0.5], "double")
    w.line(f"POINTS 5 {point_type}").data(points, point_type)
    w.cells("POLYGONS", [*tris, quad], layout)
    w.line("POINT_DATA 5")
    w.line("SCALARS Radius float 1").line("LOOKUP_TABLE default").data([1, 2, 3, 4, 5.5], "float")
    w.line("NORMALS Normals float").data(np.tile([0, 0, 1.0], 5), "float")
    w.line("CELL_DATA 5")
    w.line("SCALARS Region int 1").line("LOOKUP_TABLE default").data([7, 7, 7, 7, 8], "int")
    w.line("COLOR_SCALARS Colour 3").data(
        [255] * 15 if binary else [1.0] * 15, "unsigned_char" if binary else "float"
    )
    w.write(path)
    return points, tris, quad


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
@pytest.mark.parametrize("point_type", ["float", "double"])
def test_polydata_polygons_are_read_and_the_quad_is_fan_triangulated(tmp_path, binary, point_type):
    points, tris, quad = write_pyramid(tmp_path / "p.vtk", binary, point_type)
    assert vtk_legacy.is_polydata(tmp_path / "p.vtk")
    poly = vtk_legacy.read(tmp_path / "p.vtk")
    assert poly.binary is binary and poly.title == "bronchovo test"
    assert poly.points.dtype == np.float64 and np.array_equal(poly.points, points)
    assert poly.triangles.dtype == np.int32
    assert poly.triangles.tolist() == [*tris, [0, 3, 2], [0, 2, 1]]
    assert [p.tolist() for p in poly.polygons] == [*tris, quad]
    assert poly.lines == ()
    assert np.array_equal(poly.point_data["Radius"], [1, 2, 3, 4, 5.5])
    assert poly.point_data["Normals"].shape == (5, 3) and (poly.point_data["Normals"][:, 2] == 1).all()
    assert poly.cell_data["Region"].tolist() == [7, 7, 7, 7, 8]


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
def test_vtk_5_1_offsets_and_connectivity_read_like_the_classic_layout(tmp_path, binary):
    write_pyramid(tmp_path / "classic.vtk", binary)
    write_pyramid(tmp_path / "offsets.vtk", binary, layout="offsets")
    a, b = vtk_legacy.read(tmp_path / "classic.vtk"), vtk_legacy.read(tmp_path / "offsets.vtk")
    assert np.array_equal(a.points, b.points) and np.array_equal(a.triangles, b.triangles)
    assert np.array_equal(a.point_data["Radius"], b.point_data["Radius"])


def test_a_slicer_style_binary_model_with_metadata_blocks_reads(tmp_path):
    # 3D Slicer 5 writes models as VTK 5.1 binary, with METADATA blocks after the arrays.
    rng = np.random.default_rng(3)
    points = rng.normal(0, 20, (40, 3))
    tris = rng.integers(0, 40, (30, 3)).tolist()
    w = LegacyVtkWriter(True, "5.1", "vtk output")
    w.line("POINTS 40 float").data(points, "float")
    w.line("METADATA").line("INFORMATION 2")
    w.line("NAME L2_NORM_RANGE LOCATION vtkDataArray").line("DATA 2 1.5 50.25")
    w.line("NAME L2_NORM_FINITE_RANGE LOCATION vtkDataArray").line("DATA 2 1.5 50.25").line("")
    w.cells("POLYGONS", tris, "offsets")
    w.line("POINT_DATA 40").line("NORMALS Normals float").data(np.tile([1.0, 0, 0], 40), "float")
    w.line("METADATA").line("INFORMATION 0").line("")
    w.line("FIELD FieldData 1").line("Curvature 1 40 double").data(np.arange(40) / 8, "double")
    w.line("METADATA").line("INFORMATION 0").line("")
    w.write(tmp_path / "model.vtk")
    poly = vtk_legacy.read(tmp_path / "model.vtk")
    assert np.allclose(poly.points, points, atol=1e-5) and poly.triangles.tolist() == tris
    assert np.array_equal(poly.point_data["Curvature"], np.arange(40) / 8)


def test_ascii_string_arrays_in_field_data_are_passed_over(tmp_path):
    w = LegacyVtkWriter(False).line("FIELD FieldData 2").line("Names 1 2 string").line("trachea").line("")
    w.line("Time 1 1 double").data([2.5], "double")
    w.line("POINTS 2 float").data([0, 0, 0, 1, 2, 3], "float").cells("LINES", [[0, 1]])
    w.write(tmp_path / "s.vtk")
    poly = vtk_legacy.read(tmp_path / "s.vtk")
    assert [x.tolist() for x in poly.lines] == [[0, 1]] and poly.points[1].tolist() == [1, 2, 3]


@pytest.mark.parametrize("layout", ["classic", "offsets"])
@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
def test_lines_come_back_as_polylines_with_their_radius(tmp_path, binary, layout):
    points = np.column_stack([np.arange(7.0), np.zeros(7), np.zeros(7)])
    lines = [[0, 1, 2, 3], [3, 4], [6, 5, 4, 2]]
    w = LegacyVtkWriter(binary, "5.1" if layout == "offsets" else "4.2")
    w.line("POINTS 7 double").data(points, "double")
    w.cells("LINES", lines, layout)
    w.line("POINT_DATA 7").line("SCALARS Radius double").line("LOOKUP_TABLE default")
    w.data(np.linspace(9, 3, 7), "double")
    w.write(tmp_path / "c.vtk")
    poly = vtk_legacy.read(tmp_path / "c.vtk")
    assert [x.tolist() for x in poly.lines] == lines and len(poly.triangles) == 0
    assert np.allclose(poly.point_data["Radius"], np.linspace(9, 3, 7))


def test_triangle_strips_split_into_triangles_of_one_orientation(tmp_path):
    points = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0]], float)
    w = LegacyVtkWriter(False).line("POINTS 5 float").data(points, "float")
    w.cells("TRIANGLE_STRIPS", [[0, 1, 2, 3, 4]])
    w.write(tmp_path / "s.vtk")
    poly = vtk_legacy.read(tmp_path / "s.vtk")
    assert poly.triangles.tolist() == [[0, 1, 2], [2, 1, 3], [2, 3, 4]]
    normals = [np.cross(*(points[t[1:]] - points[t[0]])) for t in poly.triangles]
    assert all(n[2] < 0 for n in normals)  # all three face the same way


def test_malformed_files_raise_one_error_naming_the_file(tmp_path):
    (tmp_path / "text.vtk").write_text("solid not a vtk file\n")
    with pytest.raises(VtkError, match="text.vtk.*not a legacy VTK"):
        vtk_legacy.read(tmp_path / "text.vtk")
    with pytest.raises(VtkError, match="missing.vtk"):
        vtk_legacy.read(tmp_path / "missing.vtk")
    write_pyramid(tmp_path / "full.vtk", binary=True)
    data = (tmp_path / "full.vtk").read_bytes()
    cut = data.index(b"POINTS 5 float\n") + len(b"POINTS 5 float\n") + 30
    (tmp_path / "cut.vtk").write_bytes(data[:cut])
    with pytest.raises(VtkError, match="cut.vtk.*POINTS.*ends 30 bytes early"):
        vtk_legacy.read(tmp_path / "cut.vtk")
    w = LegacyVtkWriter(False).line("POINTS 2 float").data(np.zeros((2, 3)), "float")
    w.cells("LINES", [[0, 5]]).write(tmp_path / "index.vtk")
    with pytest.raises(VtkError, match=r"index.vtk.*LINES.*outside 0..1"):
        vtk_legacy.read(tmp_path / "index.vtk")
    w = LegacyVtkWriter(False).line("POINTS 1 float").data(np.zeros(3), "float").line("SPHERES 1 2")
    w.write(tmp_path / "odd.vtk")
    with pytest.raises(VtkError, match="odd.vtk.*unexpected section 'SPHERES'"):
        vtk_legacy.read(tmp_path / "odd.vtk")
    w = LegacyVtkWriter(False).line("POINTS 2 float").line("0 0 0 1 1")
    w.write(tmp_path / "short.vtk")
    with pytest.raises(VtkError, match="short.vtk.*POINTS.*after 5 of 6 values"):
        vtk_legacy.read(tmp_path / "short.vtk")


def test_other_datasets_are_told_apart_and_refused(tmp_path):
    import meshio

    meshio.write(
        tmp_path / "grid.vtk",
        meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]),
        binary=True,
    )
    assert not vtk_legacy.is_polydata(tmp_path / "grid.vtk")
    assert not vtk_legacy.is_polydata(tmp_path / "absent.vtk")
    with pytest.raises(VtkError, match="grid.vtk.*DATASET UNSTRUCTURED_GRID, expected POLYDATA"):
        vtk_legacy.read(tmp_path / "grid.vtk")


def test_the_same_mesh_reads_as_meshio_reads_its_unstructured_grid(tmp_path):
    # A cross check of the binary conventions (big-endian, int32 cells, float points) against meshio.
    import meshio

    rng = np.random.default_rng(11)
    points = rng.normal(0, 30, (25, 3)).astype(np.float32).astype(np.float64)
    tris = rng.integers(0, 25, (18, 3))
    meshio.write(tmp_path / "grid.vtk", meshio.Mesh(points, [("triangle", tris)]), binary=True)
    ref = meshio.read(tmp_path / "grid.vtk")
    w = LegacyVtkWriter(True).line("POINTS 25 float").data(points, "float")
    w.cells("POLYGONS", tris.tolist()).write(tmp_path / "poly.vtk")
    ours = vtk_legacy.read(tmp_path / "poly.vtk")
    assert np.array_equal(ours.points, ref.points) and np.array_equal(ours.triangles, ref.cells[0].data)


def test_ascii_bit_scalars_read_as_zeros_and_ones(tmp_path):
    # An ASCII "bit" array once raised inside the reader (a dtype class where a dtype was needed).
    w = LegacyVtkWriter(False).line("POINTS 3 float").data(np.eye(3), "float").cells("LINES", [[0, 1, 2]])
    w.line("POINT_DATA 3").line("SCALARS flag bit").line("LOOKUP_TABLE default").line("1 0 1")
    w.write(tmp_path / "bits.vtk")
    flag = vtk_legacy.read(tmp_path / "bits.vtk").point_data["flag"]
    assert flag.tolist() == [1, 0, 1] and flag.dtype == np.uint8
