import json
import logging
import subprocess
import sys

import numpy as np
import pytest

from shared.airway_map import SCHEMA, AirwayMap, MapError, anatomical_labels, frame_axes
from sim.tree import TreeParams, generate_tree
from tests.helpers import REPO, LegacyVtkWriter, symmetric_bifurcation

# sim frame -> LPS: the trachea runs down sim +x (caudal, LPS -z); the sim's right (+y) is LPS -x.
R_LPS_SIM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def tree():
    return generate_tree(5, TreeParams(generations=6))


@pytest.fixture(scope="module")
def airway(tree):
    return AirwayMap.from_tree(tree)


def brute_nearest(airway: AirwayMap, q: np.ndarray, step_mm: float = 0.01):
    """(branch, s, distance) per point, by sampling every centreline every ``step_mm``."""
    ids, ss, pts = [], [], []
    for b in airway:
        s = np.linspace(0, b.length_mm, int(b.length_mm / step_mm) + 2)
        ids.append(np.full(len(s), b.id))
        ss.append(s)
        pts.append(airway.point_at(b.id, s)[0])
    ids, ss, pts = np.concatenate(ids), np.concatenate(ss), np.concatenate(pts)
    out = []
    for p in q:
        d = np.linalg.norm(pts - p, axis=1)
        k = int(np.argmin(d))
        out.append((int(ids[k]), float(ss[k]), float(d[k])))
    return out


def test_the_sim_tree_becomes_a_map_with_the_same_ids_geometry_and_lobes(tree, airway):
    assert len(airway) == len(tree) and airway.root == 0 and airway.frame == "sim"
    assert airway.source == "sim:5"
    for b, m in zip(tree.branches, airway, strict=True):
        assert m.id == b.id and m.parent == b.parent and m.children == b.children
        assert m.generation == b.generation
        assert np.array_equal(m.points_mm, np.stack([b.start, b.end]))
        assert np.array_equal(m.radii_mm, [b.radius_start_mm, b.radius_end_mm])
        assert m.length_mm == pytest.approx(b.length_mm, abs=1e-12)
        assert m.lobe == b.lobe
    labels = [m.label for m in airway]
    assert len(set(labels)) == len(labels)
    for name in ("trachea", "RMB", "LMB", "BI", "RUL", "RML", "RLL", "LUL", "LLL"):
        b = airway.by_label(name)
        assert b.lobe == name and tree[b.id].lobe == name
    assert airway.by_label("trachea").id == 0


def test_a_tree_without_lobes_is_labelled_from_its_shape_in_the_sim_frame():
    tree = symmetric_bifurcation()  # from_segments: every lobe "unknown"; child 2 goes to +y
    airway = AirwayMap.from_tree(tree)
    assert [b.label for b in airway] == ["trachea", "LMB", "RMB"] and airway.source == "sim"


def test_path_codes_below_a_lobe_put_the_wider_child_first(airway):
    rll = airway.by_label("RLL")
    a, b = (airway[c] for c in rll.children)
    first, second = (a, b) if a.label == "RLL.1" else (b, a)
    assert (first.label, second.label) == ("RLL.1", "RLL.2")
    assert first.radii_mm[0] >= second.radii_mm[0]
    deeper = airway[first.children[0]]
    assert deeper.label.startswith("RLL.1.") and deeper.lobe == "RLL" and deeper.generation == 5


def test_from_tree_round_trips_through_airway_json_exactly(airway, tmp_path):
    rng = np.random.default_rng(4)
    vertices = rng.normal(0, 30, (50, 3))
    faces = rng.integers(0, 50, (80, 3)).astype(np.int32)
    with_surface = AirwayMap(airway.branches, (vertices, faces), airway.frame, airway.source)
    with_surface.save(tmp_path / "airway.json")
    doc = json.loads((tmp_path / "airway.json").read_text())
    assert doc["schema"] == SCHEMA and doc["units"] == "mm" and doc["frame"] == "sim"
    assert doc["surface"] == {"file": "airway.surface.npz"} and (tmp_path / "airway.surface.npz").is_file()
    back = AirwayMap.load(tmp_path / "airway.json")
    assert len(back) == len(airway) and back.frame == "sim"
    for a, b in zip(airway, back, strict=True):
        assert (a.id, a.parent, a.children, a.label, a.lobe, a.generation) == (
            b.id,
            b.parent,
            b.children,
            b.label,
            b.lobe,
            b.generation,
        )
        assert np.array_equal(a.points_mm, b.points_mm) and np.array_equal(a.radii_mm, b.radii_mm)
    assert np.allclose(back.surface[0], vertices, atol=1e-4) and np.array_equal(back.surface[1], faces)


def test_airway_json_loads_without_torch_trimesh_or_meshio(airway, tmp_path):
    airway.save(tmp_path / "airway.json")
    code = (
        "import sys; from shared.airway_map import AirwayMap; "
        f"m = AirwayMap.load({str(tmp_path / 'airway.json')!r}); "
        "bad = [k for k in ('torch', 'trimesh', 'meshio', 'scipy') if k in sys.modules]; "
        "print(len(m), bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [str(len(airway)), "[]"]


def test_point_at_interpolates_on_the_polyline_and_clamps(airway):
    b = airway.by_label("RMB")
    p, t, r = airway.point_at(b.id, [-5.0, 0.0, b.length_mm / 2, b.length_mm, b.length_mm + 9])
    assert np.allclose(p[0], b.start_mm) and np.allclose(p[1], b.start_mm)
    assert np.allclose(p[2], (b.start_mm + b.end_mm) / 2) and np.allclose(p[3:], b.end_mm)
    assert np.allclose(t, (b.end_mm - b.start_mm) / b.length_mm)
    assert np.allclose(r[2], b.radii_mm.mean()) and np.allclose(r[4], b.radii_mm[1])
    p1, t1, r1 = airway.point_at(b.id, 3.0)
    assert p1.shape == (3,) and t1.shape == (3,) and r1.shape == ()
    assert np.linalg.norm(p1 - b.start_mm) == pytest.approx(3.0)


def test_point_at_on_a_bent_polyline_follows_each_segment():
    m = AirwayMap.from_rows(
        [{"id": 0, "parent": None, "points": [[0, 0, 0], [10, 0, 0], [10, 5, 0]], "radii": [4, 2, 1]}],
        frame="sim",
    )
    p, t, r = m.point_at(0, np.array([[5.0, 12.0], [15.0, 0.0]]))
    assert p.shape == (2, 2, 3) and t.shape == (2, 2, 3) and r.shape == (2, 2)
    assert np.allclose(p[0, 0], [5, 0, 0]) and np.allclose(p[0, 1], [10, 2, 0])
    assert np.allclose(p[1, 0], [10, 5, 0]) and np.allclose(p[1, 1], [0, 0, 0])
    assert np.allclose(t[0, 0], [1, 0, 0]) and np.allclose(t[0, 1], [0, 1, 0])
    assert np.allclose(r[0], [3.0, 1.6]) and m[0].length_mm == 15.0


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """A map with many-point centrelines: a small sim tree's paths through OBJ."""
    path = tmp_path_factory.mktemp("obj") / "c.obj"
    write_obj(path, root_to_leaf_paths(generate_tree(2, TreeParams(generations=4)), np.random.default_rng(9)))
    return AirwayMap.load(path)


@pytest.mark.parametrize("which", ["from_tree", "imported"])
def test_nearest_matches_brute_force_on_random_points(request, which):
    airway = request.getfixturevalue("airway" if which == "from_tree" else which)
    assert which == "from_tree" or min(len(b.points_mm) for b in airway) > 3
    rng = np.random.default_rng(7)
    lo = np.min([b.points_mm.min(0) for b in airway], axis=0) - 10
    hi = np.max([b.points_mm.max(0) for b in airway], axis=0) + 10
    q = rng.uniform(lo, hi, (60, 3))
    branch, s, dist = airway.nearest(q, chunk=500)  # a small chunk: several passes
    assert branch.shape == s.shape == dist.shape == (60,)
    for i, (bid, s_ref, d_ref) in enumerate(brute_nearest(airway, q)):
        assert dist[i] == pytest.approx(d_ref, abs=1e-3)
        p, _, _ = airway.point_at(int(branch[i]), s[i])
        assert np.linalg.norm(p - q[i]) == pytest.approx(dist[i], abs=1e-9)
        if bid == branch[i]:
            assert s[i] == pytest.approx(s_ref, abs=0.05)
        else:  # a near tie at a junction: the other branch must be as close
            assert abs(d_ref - dist[i]) < 1e-3


def test_points_on_the_centreline_are_found_at_distance_zero(airway):
    b = airway.by_label("LUL")
    pts, _, _ = airway.point_at(b.id, np.array([0.3, 0.5, 0.9]) * b.length_mm)
    branch, s, dist = airway.nearest(pts)
    assert np.allclose(dist, 0, atol=1e-9) and (branch == b.id).all()
    assert np.allclose(s, np.array([0.3, 0.5, 0.9]) * b.length_mm)


def test_path_goes_up_to_the_common_ancestor_then_down(airway):
    rll, lul = airway.by_label("RLL").id, airway.by_label("LUL").id
    bi, rmb, lmb = (airway.by_label(x).id for x in ("BI", "RMB", "LMB"))
    assert airway.path(rll, lul) == [rll, bi, rmb, 0, lmb, lul]
    assert airway.path(lul, rll) == [lul, lmb, 0, rmb, bi, rll]
    assert airway.path(rll, rll) == [rll]
    assert airway.path(0, rll) == [0, rmb, bi, rll] == airway.ancestors(rll)
    assert airway.path(rll, rmb) == [rll, bi, rmb]
    assert airway.ancestors(0) == [0]


def test_anatomical_labels_in_lps_tell_right_from_left_and_up_from_down():
    # Trachea down -z; RMB to -x (patient right in LPS); RUL up, BI down; RML/RLL; LUL up, LLL down.
    pts = {
        0: [[0, 0, 0], [0, 0, -100]],
        1: [[0, 0, -100], [-20, 0, -115]],  # RMB
        2: [[0, 0, -100], [25, 0, -120]],  # LMB
        3: [[-20, 0, -115], [-35, 0, -100]],  # RUL: superior
        4: [[-20, 0, -115], [-25, 0, -140]],  # BI
        5: [[-25, 0, -140], [-30, -20, -145]],  # RML: anterior, less inferior
        6: [[-25, 0, -140], [-28, 5, -170]],  # RLL
        7: [[25, 0, -120], [40, 0, -100]],  # LUL
        8: [[25, 0, -120], [35, 0, -160]],  # LLL
    }
    parents = [None, 0, 0, 1, 1, 4, 4, 2, 2]
    points = [np.array(pts[i], float) for i in range(9)]
    radii = [np.ones(2) for _ in range(9)]
    labels, lobes = anatomical_labels(parents, points, radii, "LPS")
    assert labels == ["trachea", "RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL"]
    assert lobes == labels
    # In RAS +x is the patient's right, so the same coordinates swap the sides.
    ras, _ = anatomical_labels(parents, points, radii, "RAS")
    assert ras[1:3] == ["LMB", "RMB"]


def test_an_unknown_frame_gives_path_codes_with_a_warning(caplog):
    parents = [None, 0, 0, 1]
    points = [np.array([[0, 0, 0], [0, 0, 1.0]]) + i for i in range(4)]
    with caplog.at_level(logging.WARNING):
        labels, lobes = anatomical_labels(parents, points, [np.ones(2)] * 4, "scanner")
    assert labels == ["trachea", "B1", "B2", "B1.1"]
    assert lobes == ["trachea", "unknown", "unknown", "unknown"]
    assert "path codes" in caplog.text


def test_frame_axes_name_patient_right_and_superior():
    right, sup = frame_axes("LPS")
    assert np.array_equal(right, [-1, 0, 0]) and np.array_equal(sup, [0, 0, 1])
    right, sup = frame_axes("RAS")
    assert np.array_equal(right, [1, 0, 0]) and np.array_equal(sup, [0, 0, 1])
    right, sup = frame_axes("sim")
    assert np.array_equal(right, [0, 1, 0]) and np.array_equal(sup, [-1, 0, 0])
    assert frame_axes("LLS") is None and frame_axes("xyz") is None


# --- centreline polylines ------------------------------------------------------------------------


def root_to_leaf_paths(tree, rng, noise_mm=0.05, step_mm=0.7, reverse=0.7):
    """Each leaf's path from the trachea's start, in LPS, sampled every ``step_mm`` with noise; a
    share of them written leaf first, as 3D Slicer does. Returns the paths in shuffled order."""
    paths = []
    for leaf in tree.leaves:
        ids = tree.path_to(leaf.id)
        corners = np.array([tree[ids[0]].start, *[tree[i].start for i in ids[1:]], leaf.end]) @ R_LPS_SIM.T
        pts = [corners[0]]
        for a, b in zip(corners[:-1], corners[1:], strict=True):
            n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_mm)))
            pts += [a + (b - a) * t for t in np.arange(1, n + 1) / n]
        pts = np.array(pts) + rng.normal(0, noise_mm, (len(pts), 3))
        paths.append(pts[::-1] if rng.random() < reverse else pts)
    return [paths[k] for k in rng.permutation(len(paths))]


def write_obj(path, paths, segments=False):
    """One object per path, as one ``l`` polyline or as two-point ``l`` segments."""
    lines, n = [], 0
    for k, pts in enumerate(paths):
        lines.append(f"o CenterlinePath{k}")
        lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in pts]
        idx = list(range(n + 1, n + len(pts) + 1))
        if segments:
            lines += [f"l {a} {b}" for a, b in zip(idx[:-1], idx[1:], strict=True)]
        else:
            lines.append("l " + " ".join(map(str, idx)))
        n += len(pts)
    path.write_text("# written like vtkOBJWriter\n" + "\n".join(lines) + "\n")


def branch_ends_lps(tree):
    """Where each sim branch ends along a root-to-leaf path (its children's start, or its end), in LPS."""
    return np.array(
        [(tree[b.children[0]].start if b.children else b.end) @ R_LPS_SIM.T for b in tree.branches]
    )


def matched(tree, airway):
    """For each sim branch, the map branch ending nearest to it; and that distance."""
    ends = branch_ends_lps(tree)
    got = np.array([b.end_mm for b in airway])
    d = np.linalg.norm(ends[:, None] - got[None], axis=2)
    return d.argmin(axis=1), d.min(axis=1)


def test_obj_paths_leaf_first_in_any_order_give_back_the_tree_and_its_main_bronchi(tree, tmp_path, caplog):
    paths = root_to_leaf_paths(tree, np.random.default_rng(1))
    write_obj(tmp_path / "centreline.obj", paths)
    with caplog.at_level(logging.WARNING):
        airway = AirwayMap.load(tmp_path / "centreline.obj")
    assert airway.frame == "LPS" and len(airway) == len(tree)
    index, err = matched(tree, airway)
    assert len(set(index)) == len(tree) and err.max() < 1.0
    for b in tree.branches:
        mapped = airway[index[b.id]]
        assert mapped.parent == (None if b.parent is None else index[b.parent])
        assert mapped.generation == b.generation
    for name in ("trachea", "RMB", "LMB"):
        want = next(b.id for b in tree.branches if b.lobe == name)
        assert airway.by_label(name).id == index[want]
    trachea = airway.by_label("trachea")
    assert np.linalg.norm(trachea.start_mm) < 0.3  # the root end, though most paths were leaf first
    for b in airway:  # children start exactly where their parent ends
        if b.parent is not None:
            assert np.array_equal(b.start_mm, airway[b.parent].end_mm)
    assert "no radius and no surface" in caplog.text  # the default radii, said once
    assert caplog.text.count("no radius") == 1
    assert airway[0].radii_mm[0] == pytest.approx(9.0)


def test_obj_segments_and_several_files_load_like_one_polyline_per_path(tree, tmp_path):
    paths = root_to_leaf_paths(tree, np.random.default_rng(2))
    write_obj(tmp_path / "one.obj", paths)
    write_obj(tmp_path / "a.obj", paths[: len(paths) // 2], segments=True)
    write_obj(tmp_path / "b.obj", paths[len(paths) // 2 :], segments=True)
    one = AirwayMap.load(tmp_path / "one.obj")
    split = AirwayMap.load([tmp_path / "a.obj", tmp_path / "b.obj"])
    assert len(one) == len(split) == len(tree)
    assert sorted(b.label for b in one) == sorted(b.label for b in split)
    for b in one:
        other = split.by_label(b.label)
        assert np.allclose(b.end_mm, other.end_mm) and b.generation == other.generation


def test_the_frame_a_slicer_file_names_in_its_header_is_used_and_checked(tmp_path):
    tree = generate_tree(6, TreeParams(generations=3))
    paths_lps = root_to_leaf_paths(tree, np.random.default_rng(6))
    paths_ras = [p * [-1, -1, 1] for p in paths_lps]  # RAS = LPS with x and y negated
    write_obj(tmp_path / "c.obj", paths_ras)
    text = (tmp_path / "c.obj").read_text().replace("# written like vtkOBJWriter", "# 3D Slicer output.")
    (tmp_path / "c.obj").write_text(text.replace("output.", "output. SPACE=RAS", 1))
    airway = AirwayMap.load(tmp_path / "c.obj")
    assert airway.frame == "RAS"
    rmb = next(b.id for b in tree.branches if b.lobe == "RMB")
    end = (tree[tree[rmb].children[0]].start if tree[rmb].children else tree[rmb].end) @ R_LPS_SIM.T
    assert np.linalg.norm(airway.by_label("RMB").end_mm - end * [-1, -1, 1]) < 1.0
    vertices, faces = ring_surface(tree)
    (tmp_path / "s.stl").write_bytes(b"3D Slicer output. SPACE=LPS".ljust(80) + b"\0\0\0\0")
    with pytest.raises(MapError, match="s.stl says SPACE=LPS but the centreline is in RAS"):
        AirwayMap.load(tmp_path / "c.obj", surface=tmp_path / "s.stl")


def test_a_binary_vtk_centreline_keeps_its_radius_array(tree, tmp_path):
    rng = np.random.default_rng(3)
    paths = root_to_leaf_paths(tree, rng, noise_mm=0.0, reverse=1.0)  # all leaf first
    points = np.concatenate(paths)
    # The radius at each sample: that of the sim branch it is nearest to (in the sim frame).
    sim = AirwayMap.from_tree(tree)
    branch, s, _ = sim.nearest(points @ R_LPS_SIM)
    radius = np.array([sim.point_at(int(b), x)[2] for b, x in zip(branch, s, strict=True)])
    lines, n = [], 0
    for p in paths:
        lines.append(list(range(n, n + len(p))))
        n += len(p)
    w = LegacyVtkWriter(binary=True, version="5.1")
    w.line(f"POINTS {len(points)} float").data(points, "float")
    w.cells("LINES", lines, "offsets")
    w.line(f"POINT_DATA {len(points)}").line("SCALARS Radius double 1").line("LOOKUP_TABLE default")
    w.data(radius, "double")
    w.write(tmp_path / "centreline.vtk")
    airway = AirwayMap.load(tmp_path / "centreline.vtk")
    assert len(airway) == len(tree)
    index, err = matched(tree, airway)
    assert err.max() < 1.0
    for b in tree.branches:
        mid = airway.point_at(int(index[b.id]), airway[index[b.id]].length_mm / 2)[2]
        assert mid == pytest.approx(b.radius_at(0.5), rel=0.05)


def ring_surface(tree, ring_step_mm=0.5, sides=48):
    """A tube of vertex rings around every sim branch (faces between rings), in LPS: radii ground truth."""
    vertices, faces = [], []
    for b in tree.branches:
        e1 = np.cross(b.direction, [0.0, 0.0, 1.0] if abs(b.direction[2]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(b.direction, e1)
        n_rings = max(2, int(b.length_mm / ring_step_mm))
        angle = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        base = sum(len(v) for v in vertices)
        for i, t in enumerate(np.linspace(0, 1, n_rings)):
            c = b.start + t * (b.end - b.start)
            r = b.radius_at(t)
            vertices.append(c + r * (np.cos(angle)[:, None] * e1 + np.sin(angle)[:, None] * e2))
            if i:
                a0, a1 = base + (i - 1) * sides, base + i * sides
                k = np.arange(sides)
                faces += np.column_stack([a0 + k, a0 + (k + 1) % sides, a1 + k]).tolist()
                faces += np.column_stack([a1 + k, a0 + (k + 1) % sides, a1 + (k + 1) % sides]).tolist()
    return np.concatenate(vertices) @ R_LPS_SIM.T, np.array(faces, np.int32)


def test_a_surface_gives_the_radii_of_branches_recovered_from_paths(tmp_path):
    tree = generate_tree(8, TreeParams(generations=4))
    write_obj(tmp_path / "c.obj", root_to_leaf_paths(tree, np.random.default_rng(4)))
    vertices, faces = ring_surface(tree)
    airway = AirwayMap.load(tmp_path / "c.obj", surface=(vertices, faces))
    assert airway.surface is not None and len(airway.surface[1]) == len(faces)
    index, _ = matched(tree, airway)
    for b in tree.branches:
        m = airway[index[b.id]]
        mid = m.radii_mm[len(m.radii_mm) // 4 : 3 * len(m.radii_mm) // 4]
        assert np.median(mid) == pytest.approx(b.radius_at(0.5), rel=0.05)


def test_a_surface_file_in_legacy_vtk_is_read_with_numpy_only(tmp_path):
    tree = generate_tree(9, TreeParams(generations=3))
    write_obj(tmp_path / "c.obj", root_to_leaf_paths(tree, np.random.default_rng(5)))
    vertices, faces = ring_surface(tree)
    w = LegacyVtkWriter(binary=True).line(f"POINTS {len(vertices)} float").data(vertices, "float")
    w.cells("POLYGONS", faces.tolist()).write(tmp_path / "surface.vtk")
    airway = AirwayMap.load(tmp_path / "c.obj", surface=tmp_path / "surface.vtk")
    assert np.allclose(airway.surface[0], vertices, atol=1e-4)
    trachea = airway.by_label("trachea")
    assert np.median(trachea.radii_mm) == pytest.approx(tree[0].radius_at(0.5), rel=0.05)
    airway.save(tmp_path / "airway.json")
    back = AirwayMap.load(tmp_path / "airway.json")
    assert np.array_equal(back.surface[1], faces) and back.frame == "LPS"


def test_the_sim_centreline_json_loads_with_continuations_joined_and_radii(tmp_path):
    # Rows 0 and 5 are one trachea in two pieces; 1 and 2 its children, as `sim --centreline` reads it.
    doc = {
        "frame": "LPS",
        "branches": [
            {"id": 5, "parent": 0, "points": [[0, 0, -60], [0, 0, -100]], "radius": 8},
            {"id": 0, "parent": None, "points": [[0, 0, 0], [0, 0, -60]], "radius": 8},
            {"id": 1, "parent": 5, "points": [[0, 0, -100], [-25, 0, -130]], "radius": 6},
            {"id": 2, "parent": 5, "points": [[0, 0, -100], [30, 0, -125]], "radii": [5, 4.5]},
        ],
    }
    (tmp_path / "c.json").write_text(json.dumps(doc))
    airway = AirwayMap.load(tmp_path / "c.json")
    assert len(airway) == 3 and airway.frame == "LPS"
    trachea = airway.by_label("trachea")
    assert trachea.points_mm.tolist() == [[0, 0, 0], [0, 0, -60], [0, 0, -100]]
    assert trachea.length_mm == 100 and trachea.radii_mm.tolist() == [8, 8, 8]
    assert airway.by_label("RMB").points_mm[-1].tolist() == [-25, 0, -130]  # patient right is -x in LPS
    assert airway.by_label("LMB").radii_mm.tolist() == [5, 4.5]
    assert airway.by_label("RMB").parent == trachea.id
    assert AirwayMap.load(tmp_path / "c.json", frame="RAS").by_label("RMB").points_mm[-1][0] == 30


# --- malformed maps ----------------------------------------------------------------------------


def airway_doc(**change):
    doc = {
        "schema": SCHEMA,
        "units": "mm",
        "frame": "LPS",
        "branches": [
            {"id": 0, "parent": None, "points": [[0, 0, 0], [0, 0, -100]], "radii": [8, 8]},
            {"id": 1, "parent": 0, "points": [[0, 0, -100], [-20, 0, -120]], "radii": [6, 6]},
            {"id": 2, "parent": 0, "points": [[0, 0, -100], [20, 0, -120]], "radii": [5, 5]},
        ],
    }
    doc.update(change)
    return doc


def with_branch(k, **change):
    doc = airway_doc()
    doc["branches"][k] = {**doc["branches"][k], **change}
    return doc


BAD_JSON = {
    "wrong schema": (airway_doc(schema="bronchovo.airway/9"), "schema 'bronchovo.airway/9'"),
    "no root": (with_branch(0, parent=2), "cycle|one root"),
    "two roots": (with_branch(1, parent=None), "expected one root.*found 2"),
    "missing parent": (with_branch(2, parent=7), "branch 2: parent 7 does not exist"),
    "cycle": (
        airway_doc(
            branches=[
                *airway_doc()["branches"],
                {"id": 3, "parent": 4, "points": [[0, 0, -100], [0, 5, -110]], "radii": [2, 2]},
                {"id": 4, "parent": 3, "points": [[0, 5, -110], [0, 9, -120]], "radii": [2, 2]},
            ]
        ),
        "form a cycle",
    ),
    "one point": (with_branch(1, points=[[0, 0, -100]], radii=[6]), "branch 1: points must be at least 2"),
    "nan": (with_branch(2, points=[[0, 0, -100], [float("nan"), 0, 0]]), "branch 2: non-finite"),
    "radius zero": (with_branch(1, radii=[6, 0]), "branch 1: radii must be finite and > 0"),
    "radii count": (with_branch(1, radii=[6, 6, 6]), "branch 1: 3 radii for 2 points"),
    "far child": (
        with_branch(2, points=[[60, 0, -100], [80, 0, -120]]),
        "branch 2 starts 60.0 mm from its parent 0",
    ),
    "duplicate id": (with_branch(2, id=1), "duplicate branch id 1"),
    "no branches": (airway_doc(branches=[]), "'branches' must be a non-empty list"),
    "bad id": (with_branch(2, id="two"), "id 'two' is not an integer"),
    "no frame": (airway_doc(frame=""), "'frame' must name"),
    "repeated label": (
        airway_doc(branches=[{**b, "label": "trachea", "lobe": "trachea"} for b in airway_doc()["branches"]]),
        "labels must be unique",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_JSON))
def test_each_malformed_airway_json_is_one_map_error_naming_the_file(tmp_path, case):
    doc, message = BAD_JSON[case]
    (tmp_path / "airway.json").write_text(json.dumps(doc))
    with pytest.raises(MapError, match=message) as err:
        AirwayMap.load(tmp_path / "airway.json")
    text = str(err.value)
    assert str(tmp_path / "airway.json") in text and "\n" not in text


def test_a_valid_airway_json_without_labels_is_labelled_from_its_frame(tmp_path):
    (tmp_path / "airway.json").write_text(json.dumps(airway_doc()))
    airway = AirwayMap.load(tmp_path / "airway.json")
    assert [b.label for b in airway] == ["trachea", "RMB", "LMB"]


BAD_FILES = {
    "missing.json": (None, "airway map file not found: .*missing.json"),
    "text.json": ("{not json", "text.json: not JSON"),
    "list.json": ("[1, 2]", "list.json: expected a JSON object"),
    "other.json": ('{"nodes": []}', "other.json: neither an airway.json"),
    "surface.json": (
        json.dumps(airway_doc(surface={"file": "gone.npz"})),
        "surface file not found: .*gone.npz",
    ),
    "faces.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "faces.obj: no polylines.*a surface\\?"),
    "index.obj": ("v 0 0 0\nv 1 0 0\nl 1 2 3\n", "index.obj: line 3: .*outside 1..2"),
    "number.obj": ("v 0 zero 0\n", "number.obj: line 1:"),
    "apart.obj": (
        "v 0 0 0\nv 0 0 -50\nv 100 0 0\nv 100 0 -50\nl 1 2\nl 3 4\n",
        "apart.obj: path 1 has no end within 5 mm",
    ),
    "star.obj": (
        "v 0 0 0\nv 0 0 -50\nv 20 0 -70\nv -20 0 -70\nl 2 1\nl 2 3\nl 2 4\n",
        "star.obj: paths part within 1.0 mm of their common end",
    ),
    "lines.vtk": (
        "# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0 0 1 0\n"
        "POLYGONS 1 4\n3 0 1 2\n",
        "lines.vtk: no LINES",
    ),
    "grid.vtk": ("# vtk DataFile Version 4.2\nx\nASCII\nDATASET STRUCTURED_POINTS\n", "grid.vtk: DATASET"),
    "map.txt": ("", "map.txt: unsupported format"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_each_bad_map_file_is_one_map_error_naming_it(tmp_path, name):
    text, message = BAD_FILES[name]
    if text is not None:
        (tmp_path / name).write_text(text)
    with pytest.raises(MapError, match=message) as err:
        AirwayMap.load(tmp_path / name)
    assert name in str(err.value) and "\n" not in str(err.value)


def test_the_constructor_refuses_branches_that_do_not_form_one_tree(airway):
    branches = list(airway.branches)
    with pytest.raises(MapError, match="branch 1 sits at index 0"):
        AirwayMap(branches[1:], frame="sim", source="x")
    with pytest.raises(MapError, match="children"):
        b = branches[1]
        branches[1] = type(b)(b.id, b.parent, (), b.points_mm, b.radii_mm, b.label, b.lobe, b.generation)
        AirwayMap(branches, frame="sim", source="x")
