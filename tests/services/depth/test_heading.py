import numpy as np
import pytest

from services.depth.heading import box_half_angle, lead_lumen, lumen_ray, vanishing_heading
from shared.camera import Intrinsics
from shared.geometry import T_world_cam_from_state
from sim.lumens import lumen_boxes
from sim.mesh import mesh_from_tree
from sim.render import Appearance, Renderer
from tests.helpers import straight_tube

INTR = Intrinsics(128, 128, 120.0, 120.0, 63.5, 63.5)


def _blob_depth(centre=(80, 40), size=(128, 128)):
    v, u = np.mgrid[0 : size[1], 0 : size[0]]
    return (10.0 + 50.0 * np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / 40.0)).astype(np.float32)


def test_the_refined_centre_is_the_centroid_of_the_deepest_fifth():
    depth = _blob_depth()
    ray = lumen_ray(depth, np.array([60, 20, 100, 60]), INTR.K, track_id=4)
    assert ray.track_id == 4
    assert ray.centre_uv == pytest.approx((80, 40), abs=0.5)
    expected = np.linalg.solve(INTR.K, [80, 40, 1.0])
    assert np.allclose(ray.ray_cam, expected / np.linalg.norm(expected), atol=5e-3)
    assert ray.weight == pytest.approx(1 / (1e-3 + np.median(depth[20:60, 60:100])))


def test_a_boxs_half_angle_is_that_of_its_wider_side_and_an_opening_twice_as_far_spans_half():
    # A box centred on the axis, 40 px wide and 20 high: atan(20 / f) across.
    centred = box_half_angle(np.array([43.5, 53.5, 83.5, 73.5]), INTR.K)
    assert centred == pytest.approx(np.arctan(20 / 120.0), rel=1e-9)
    # An opening of radius 3 mm at 10 and at 20 mm, imaged by the pinhole: about half the angle.
    r = [box_half_angle(np.array([63.5 - 120 * 3 / d, 60, 63.5 + 120 * 3 / d, 67]), INTR.K) for d in (10, 20)]
    assert r[0] == pytest.approx(np.arctan(3 / 10), rel=1e-9)
    assert r[1] / r[0] == pytest.approx(np.arctan(3 / 20) / np.arctan(3 / 10), rel=1e-9)
    depth = _blob_depth()
    ray = lumen_ray(depth, np.array([60, 20, 100, 60]), INTR.K)
    assert ray.half_angle_rad == box_half_angle(np.array([60, 20, 100, 60]), INTR.K)


def test_closer_lumens_weigh_more_and_the_mean_is_weighted():
    near = np.full((128, 128), 10.0, np.float32)
    near[:, 64:] = 40.0
    boxes = np.array([[10, 50, 30, 70], [90, 50, 110, 70]])
    heading = vanishing_heading(near, boxes, INTR.K, np.array([1, 2]))
    w = [r.weight for r in heading.rays]
    assert w[0] == pytest.approx(4 * w[1], rel=1e-3)
    expected = w[0] * heading.rays[0].ray_cam + w[1] * heading.rays[1].ray_cam
    assert np.allclose(heading.d_cam, expected / np.linalg.norm(expected))
    assert heading.theta == pytest.approx(np.arctan2(heading.d_cam[0], heading.d_cam[2]))
    assert heading.phi == pytest.approx(np.arctan2(heading.d_cam[1], heading.d_cam[2]))


def test_the_lead_is_the_lumen_nearest_the_optical_axis_and_boosting_it_pulls_the_heading():
    depth = np.full((128, 128), 30.0, np.float32)
    # A far-off lumen on the left, one near the image centre on the right, a third at the bottom.
    boxes = np.array([[0, 50, 20, 70], [66, 54, 86, 74], [54, 100, 74, 120]])
    paper = vanishing_heading(depth, boxes, INTR.K, np.array([7, 8, 9]))
    assert paper.lead_track_id == 8 and lead_lumen(paper.rays).track_id == 8
    lead_ray = paper.rays[1].ray_cam
    tripled = vanishing_heading(depth, boxes, INTR.K, np.array([7, 8, 9]), lead_boost=3.0)
    w = [r.weight * (3.0 if r.track_id == 8 else 1.0) for r in tripled.rays]
    expected = sum(wi * r.ray_cam for wi, r in zip(w, tripled.rays, strict=True))
    assert np.allclose(tripled.d_cam, expected / np.linalg.norm(expected))
    assert tripled.d_cam @ lead_ray > paper.d_cam @ lead_ray  # pulled toward the lead
    assert tripled.lead_track_id == 8
    assert lead_lumen(()) is None
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lead_boost"):
            vanishing_heading(depth, boxes, INTR.K, lead_boost=bad)


def test_no_lumen_gives_an_invalid_heading_not_a_made_up_one():
    depth = _blob_depth()
    assert not vanishing_heading(depth, np.zeros((0, 4)), INTR.K).valid
    assert vanishing_heading(depth, np.zeros((0, 4)), INTR.K).lead_track_id is None
    outside = vanishing_heading(depth, np.array([[200, 200, 260, 260]]), INTR.K)
    assert not outside.valid and outside.rays == ()
    clipped = vanishing_heading(depth, np.array([[-40, 20, 100, 60]]), INTR.K)
    assert clipped.valid


@pytest.fixture(scope="module")
def tube():
    tree = straight_tube()
    return tree, Renderer(mesh_from_tree(tree, voxel_mm=0.3), INTR, Appearance(noise_sigma=0, blur=0))


def _heading(tube, T):
    tree, renderer = tube
    render = renderer.render(T)
    boxes = lumen_boxes(render, tree, 0, tree[0].radius_start_mm)
    return vanishing_heading(render.depth_mm, np.array([b.box_xyxy for b in boxes]), INTR.K)


def test_a_straight_tube_gives_a_heading_along_the_optical_axis(tube):
    heading = _heading(tube, T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0))
    assert np.degrees(np.arccos(heading.d_cam[2])) < 1.5


@pytest.mark.parametrize("yaw_deg", [8.0, 15.0])
def test_a_yawed_camera_gives_theta_of_about_the_yaw(tube, yaw_deg):
    # theta (the model's bend) turns the camera toward +x_cam, so the tube axis appears at -yaw.
    heading = _heading(tube, T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, np.radians(yaw_deg)))
    assert np.degrees(heading.theta) == pytest.approx(-yaw_deg, abs=2.0)
    assert abs(np.degrees(heading.phi)) < 1.5
