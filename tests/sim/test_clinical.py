"""The clinical appearance: the video processor's layout (sim.clinical), `sim sequence --clinical`, and
the real-appearance artefacts (sim.appearance) that domain randomisation adds after rendering."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from shared.camera import Intrinsics
from shared.depth_png import depth_from_png
from shared.geometry import T_world_cam_from_state
from sim.appearance import ArtefactParams, Artefacts, apply_artefacts, random_artefacts
from sim.clinical import CLOCK, FRAME_SIZES, ClinicalLayout, interlace
from sim.mesh import mesh_from_tree
from sim.render import Appearance, Renderer, randomized
from tests.helpers import run_cli, straight_tube

SOURCE = (128, 128)
GREY = (100, 100, 100)


def layout(size: tuple[int, int], shape: str, seed: int = 0, **changes) -> ClinicalLayout:
    drawn = ClinicalLayout.random(np.random.default_rng(seed), size, source_size=SOURCE)
    return dataclasses.replace(drawn, shape=shape, **changes)


def grey_image(size: tuple[int, int] = SOURCE) -> np.ndarray:
    return np.full((size[1], size[0], 3), GREY, np.uint8)


def green_region(frame: np.ndarray, layout: ClinicalLayout) -> np.ndarray:
    """Where a pure-green mark shows in the field of view (the text is grey-white, never green)."""
    b, g, r = (frame[..., i].astype(int) for i in range(3))
    return (g > 180) & (r < 80) & (b < 80) & (layout.fov_mask() > 0)


# -- the layout --------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", FRAME_SIZES)
@pytest.mark.parametrize("shape", ["circle", "octagon"])
def test_the_mask_fills_the_bbox_with_its_shape(size, shape):
    lay = layout(size, shape, seed=sum(size))
    w, h = size
    mask = lay.fov_mask()
    assert mask.shape == (h, w) and mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}
    x, y, side, side_y = lay.fov_bbox_xywh
    assert side == side_y == 2 * lay.radius_px and 0.35 * h - 1 <= lay.radius_px <= 0.48 * h + 1
    assert x >= 0 and y >= 0 and x + side <= w and y + side <= h
    ys, xs = np.nonzero(mask)
    assert (xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) == lay.fov_bbox_xywh
    r = lay.radius_px
    area = (mask > 0).sum()
    top_run = (mask[y] > 0).sum()  # the field of view's first row
    if shape == "circle":
        assert area == pytest.approx(np.pi * r * r, rel=0.01)
        assert top_run < 0.3 * side
    else:
        c = lay.octagon_cut
        assert 0.25 <= c <= 0.35
        assert area == pytest.approx(4 * r * r * (1 - 2 * c * c), rel=0.01)
        assert top_run == pytest.approx(side * (1 - 2 * c), abs=2)  # a flat edge between two cut corners
    assert mask[y, x] == mask[y + side - 1, x + side - 1] == 0  # the corners are cut or round
    assert mask[y + r, x + r] == 255


def test_random_layouts_are_plausible_and_often_left_of_centre():
    layouts = [ClinicalLayout.random(np.random.default_rng(seed)) for seed in range(60)]
    assert {lay.frame_size for lay in layouts} == set(FRAME_SIZES)
    assert {lay.shape for lay in layouts} == {"circle", "octagon"}
    assert any(lay.interlaced for lay in layouts) and not all(lay.interlaced for lay in layouts)
    left = [lay.centre_xy[0] < 0.45 * lay.frame_size[0] for lay in layouts]
    assert 0.3 < np.mean(left) < 0.9
    for lay in layouts:
        assert 0 <= lay.black_level <= 12 and 0 <= lay.bezel_px <= 3
        assert any(line.startswith("ID:") for line in lay.text_lines)


def test_the_same_seed_gives_the_same_layout_and_frames():
    a, b = (ClinicalLayout.random(np.random.default_rng(7), source_size=SOURCE) for _ in range(2))
    assert a == b
    image = np.random.default_rng(1).integers(0, 255, (*SOURCE[::-1], 3), dtype=np.uint8)
    assert np.array_equal(a.progressive(image, 2.5), b.progressive(image, 2.5))
    assert ClinicalLayout.random(np.random.default_rng(8), source_size=SOURCE) != a
    assert ClinicalLayout.from_json(json.loads(json.dumps(a.to_json()))) == a


def test_a_layout_outside_its_frame_is_refused():
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="leaves"):
        ClinicalLayout((720, 576), "circle", (100, 288), 200)
    with pytest.raises(ConfigError, match="shape"):
        ClinicalLayout((720, 576), "hexagon", (360, 288), 200)


# -- mapping the sim image ---------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(720, 576), (1920, 1080)])
def test_a_transformed_box_lands_on_the_same_content(size):
    lay = layout(size, "circle", seed=3)
    box = (40, 52, 90, 71)  # x1, y1 inclusive; x2, y2 exclusive
    image = grey_image()
    image[box[1] : box[3], box[0] : box[2]] = (0, 255, 0)
    found = green_region(lay.progressive(image, 0.0), lay)
    ys, xs = np.nonzero(found)
    seen = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert np.allclose(seen, lay.transform_box(box), atol=1.5)


def test_intrinsics_project_a_point_onto_the_same_content():
    lay = layout((720, 576), "octagon", seed=5)
    sim = Intrinsics(*SOURCE, 120.0, 118.0, 63.5, 63.5, (0.01, -0.002, 0.0, 0.0))
    clinical = lay.intrinsics(sim)
    assert (clinical.width, clinical.height) == lay.frame_size and clinical.dist == sim.dist
    point = np.array([4.0, -3.0, 30.0])  # mm, camera frame

    def project(intr: Intrinsics) -> np.ndarray:
        uvw = intr.K @ point
        return uvw[:2] / uvw[2]

    uv = project(sim)
    assert np.allclose(lay.transform_points(uv), project(clinical), atol=1e-9)
    # A smooth blob at the point: its centroid in the processor frame is where the intrinsics say.
    u, v = np.meshgrid(np.arange(SOURCE[0]), np.arange(SOURCE[1]))
    blob = np.exp(-((u - uv[0]) ** 2 + (v - uv[1]) ** 2) / (2 * 3.0**2))
    image = grey_image()
    image[..., 1] = np.clip(100 + 155 * blob, 0, 255)
    image[..., 0] = image[..., 2] = np.clip(100 - 100 * blob, 0, 255)
    frame = lay.progressive(image, 0.0).astype(float)
    weight = np.clip(frame[..., 1] - 100, 0, None) * (lay.fov_mask() > 0)
    ys, xs = np.mgrid[: frame.shape[0], : frame.shape[1]]
    centroid = np.array([(xs * weight).sum(), (ys * weight).sum()]) / weight.sum()
    assert np.allclose(centroid, project(clinical), atol=0.5)


def test_depth_is_placed_in_the_field_of_view_with_zero_outside():
    lay = layout((720, 480), "octagon", seed=2)
    depth = np.full(SOURCE[::-1], 42.0, np.float32)
    depth[:, :10] = 0.0  # no hit stays invalid
    placed = lay.place(depth, cv2.INTER_NEAREST)
    inside = lay.fov_mask() > 0
    assert placed.shape == (480, 720) and placed.dtype == np.float32
    assert (placed[~inside] == 0).all()
    assert set(np.unique(placed[inside])) == {0.0, 42.0}


# -- one frame: interlacing and text -----------------------------------------------------------------


def test_interlacing_alternates_rows_between_this_frame_and_the_last():
    lay = layout((720, 576), "circle", seed=4, interlaced=True)
    x, y, side, _ = lay.fov_bbox_xywh
    centre = (slice(y + side // 3, y + 2 * side // 3), slice(x + side // 3, x + 2 * side // 3))
    processor = lay.processor()
    dark, bright = np.full((*SOURCE[::-1], 3), 40, np.uint8), np.full((*SOURCE[::-1], 3), 200, np.uint8)
    first = processor.compose(dark, 0.0)
    assert (first[centre] == 40).all()  # nothing before it: both fields from now
    second = processor.compose(bright, 0.1)[centre]
    rows = np.arange(centre[0].start, centre[0].stop)
    even, odd = second[rows % 2 == 0], second[rows % 2 == 1]
    assert (even == 200).all() and (odd == 40).all()
    third = processor.compose(dark, 0.2)[centre]  # the odd rows now come from the bright frame
    assert (third[rows % 2 == 0] == 40).all() and (third[rows % 2 == 1] == 200).all()
    progressive = dataclasses.replace(lay, interlaced=False).processor()
    progressive.compose(dark, 0.0)
    assert (progressive.compose(bright, 0.1)[centre] == 200).all()
    a, b = np.zeros((4, 3), np.uint8), np.ones((4, 3), np.uint8)
    assert interlace(a, b)[:, 0].tolist() == [0, 1, 0, 1]


@pytest.mark.parametrize("seed", range(4))
def test_the_clock_ticks_outside_the_field_of_view(seed):
    lay = ClinicalLayout.random(np.random.default_rng(seed), source_size=SOURCE)
    image = grey_image()
    before, same_second, after = (lay.progressive(image, t) for t in (0.2, 0.9, 1.2))
    assert lay.clock_text(0.2) == lay.clock_text(0.9) != lay.clock_text(1.2)
    changed = np.abs(after.astype(int) - before.astype(int)).max(axis=2) > 60
    assert changed.sum() > 10
    assert not (np.abs(same_second.astype(int) - before.astype(int)).max(axis=2) > 60).any()
    mask = lay.fov_mask() > 0
    assert not (changed & mask).any()
    boxes = dict(lay.text_boxes())
    x, y, w, h = boxes[CLOCK]
    ys, xs = np.nonzero(changed)
    assert x <= xs.min() and xs.max() < x + w and y <= ys.min() and ys.max() < y + h
    assert set(boxes) == {*lay.text_lines, CLOCK}  # every line found a place
    for bx, by, bw, bh in boxes.values():
        assert not mask[by : by + bh, bx : bx + bw].any()  # text never covers the image


# -- sim sequence --clinical -------------------------------------------------------------------------


def test_sim_sequence_clinical_writes_processor_frames_and_the_layout(tmp_path):
    out = tmp_path / "seq"
    done = run_cli(
        "sim", "sequence", "--seed", "3", "--duration", "0.5", "--fps", "10", "--size", "64x64",
        "--generations", "3", "--clinical-size", "720x480", "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    lay = ClinicalLayout.from_json(json.loads((out / "clinical_layout.json").read_text()))
    saved = json.loads((out / "clinical_layout.json").read_text())
    assert lay.frame_size == (720, 480) and lay.source_size == (64, 64)
    assert saved["fov_bbox_xywh"] == list(lay.fov_bbox_xywh)
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) == 5
    frame = cv2.imread(str(frames[0]))
    mask = lay.fov_mask() > 0
    assert frame.shape == (480, 720, 3)
    assert frame[mask].mean() > 3 * frame[~mask].mean()  # the image inside, black (and text) outside
    depth = depth_from_png(cv2.imread(str(out / "depth" / frames[0].name), cv2.IMREAD_UNCHANGED))
    assert depth.shape == (480, 720) and (depth[~mask] == 0).all() and 5 < np.median(depth[mask]) < 200
    intrinsics = Intrinsics.from_json(json.loads((out / "intrinsics.json").read_text()))
    assert (intrinsics.width, intrinsics.height) == (720, 480)
    assert intrinsics == lay.intrinsics(Intrinsics.default_for(64, 64))
    x, y, side, _ = lay.fov_bbox_xywh
    rows = [json.loads(line) for line in (out / "lumens.jsonl").read_text().splitlines()]
    boxes = [b["box_xyxy"] for row in rows for b in row["lumens"]]
    assert boxes, "a fly-through start looks down the trachea"
    for x1, y1, x2, y2 in boxes:
        assert x <= x1 < x2 <= x + side and y <= y1 < y2 <= y + side


# -- the real-appearance artefacts -------------------------------------------------------------------

ONE_AT_A_TIME = {
    "defocus": {"defocus_px": 1.5},
    "motion": {"shutter": 0.8},
    "shake": {"shake_px": 6.0},
    "colour": {"gain_bgr": (0.9, 1.0, 1.1), "offset_bgr": (0.05, 0.03, 0.02), "gamma_bgr": (1.1, 1.0, 0.9)},
    "flecks": {"flecks": 20.0},
    "bubbles": {"bubbles": 4},
    "mucus": {"mucus": 2},
    "fluid": {"fluid": 0.2},
    "noise": {"noise_levels": 3.0},
    "jpeg": {"jpeg_quality": 40},
}


def textured(seed: int = 0, size: int = 256) -> np.ndarray:
    """Something like a frame: brightness rising to the walls with fine detail, a dark lumen in the middle."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-1, 1, size), np.linspace(-1, 1, size))
    base = 60 + 150 * np.clip(np.hypot(u, v), 0, 1)
    detail = cv2.GaussianBlur(rng.normal(0, 20, (size, size)), (0, 0), 2) + rng.normal(0, 10, (size, size))
    grey = np.clip(base + detail, 0, 255)
    return np.stack([grey * 0.5, grey * 0.6, grey], axis=-1).astype(np.uint8)


def test_artefacts_off_leave_the_frame_unchanged():
    image = textured()
    assert np.array_equal(apply_artefacts(image, ArtefactParams(), np.random.default_rng(0)), image)
    assert Appearance().artefacts is None


@pytest.mark.parametrize("name", sorted(ONE_AT_A_TIME))
def test_each_artefact_changes_the_frame_the_same_way_per_seed(name):
    params = dataclasses.replace(ArtefactParams(seed=3), **ONE_AT_A_TIME[name])
    image = textured()
    motion = np.array([6.0, 2.0])
    a = apply_artefacts(image, params, np.random.default_rng(5), motion)
    b = apply_artefacts(image, params, np.random.default_rng(5), motion)
    assert a.shape == image.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert np.abs(a.astype(int) - image.astype(int)).mean() > 0.1


def test_flecks_gather_where_the_wall_is_bright_and_smear_follows_the_motion():
    image = np.full((96, 96, 3), 30, np.uint8)
    image[:, :48] = 200
    flecked = apply_artefacts(image, ArtefactParams(flecks=40.0), np.random.default_rng(1))
    saturated = flecked.min(axis=2) == 255
    assert saturated[:, :48].sum() > 10 * max(1, saturated[:, 48:].sum())
    dot = np.zeros((64, 64, 3), np.uint8)
    dot[32, 32] = 255
    smeared = apply_artefacts(
        dot, ArtefactParams(shutter=1.0), np.random.default_rng(1), np.array([8.0, 0.0])
    )
    ys, xs = np.nonzero(smeared[..., 0])
    assert np.ptp(xs) >= 6 and np.ptp(ys) <= 2  # along x, as the scene moved


def test_random_artefacts_are_drawn_from_the_seed():
    draws = [random_artefacts(np.random.default_rng(s)) for s in range(40)]
    assert random_artefacts(np.random.default_rng(3)) == draws[3]
    assert len(set(draws)) == 40
    for field in (
        "defocus_px",
        "shutter",
        "flecks",
        "bubbles",
        "mucus",
        "fluid",
        "noise_levels",
        "jpeg_quality",
    ):
        on = [getattr(d, field) > 0 for d in draws]
        assert any(on) and not all(on), field  # each effect has a probability
    artefacts = Artefacts(draws[0], 64, 48)
    with pytest.raises(ValueError):
        artefacts.apply(np.zeros((64, 64, 3), np.uint8), np.random.default_rng(0))


@pytest.fixture(scope="module")
def tube_mesh():
    return mesh_from_tree(straight_tube(), voxel_mm=0.5)


def test_randomised_renders_carry_the_artefacts_deterministically(tube_mesh):
    intr = Intrinsics(64, 64, 60.0, 60.0, 31.5, 31.5)
    app = randomized(np.random.default_rng(0), artefacts=True)
    app = dataclasses.replace(app, artefacts=dataclasses.replace(app.artefacts, **ONE_AT_A_TIME["bubbles"]))
    poses = [T_world_cam_from_state(np.array([10.0 + i, 0.5 * i, 0]), 0.02 * i, 0.0) for i in range(3)]

    def frames(appearance: Appearance) -> list[np.ndarray]:
        renderer = Renderer(tube_mesh, intr, appearance)
        return [
            renderer.render(T, np.random.default_rng([1, i]), poses[i - 1] if i else None).image_bgr
            for i, T in enumerate(poses)
        ]

    with_artefacts = frames(app)
    assert all(np.array_equal(a, b) for a, b in zip(with_artefacts, frames(app), strict=True))
    clean = frames(dataclasses.replace(app, artefacts=None))
    assert all(not np.array_equal(a, b) for a, b in zip(with_artefacts, clean, strict=True))


def test_artefacts_are_opt_in_so_the_randomised_look_is_the_one_the_weights_know():
    assert randomized(np.random.default_rng(0)).artefacts is None
    with_them = randomized(np.random.default_rng(0), artefacts=True)
    assert with_them.artefacts is not None
    assert dataclasses.replace(with_them, artefacts=None) == randomized(np.random.default_rng(0))
