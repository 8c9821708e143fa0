import dataclasses

import cv2
import numpy as np
import pytest

from shared.camera import Intrinsics
from shared.errors import ConfigError
from shared.geometry import T_world_cam_from_state, rot_x, rot_z
from sim.lumens import branch_at, lumen_boxes
from sim.mesh import load_surface, mesh_from_tree
from sim.render import LOOKS, PHANTOM, Appearance, Renderer, camera_rays, look_named
from tests.helpers import straight_tube, symmetric_bifurcation

INTR = Intrinsics(128, 128, 120.0, 120.0, 63.5, 63.5)
PLAIN = Appearance(noise_sigma=0.0, blur=0.0)


@pytest.fixture(scope="module")
def tube():
    tree = straight_tube()
    return tree, mesh_from_tree(tree, voxel_mm=0.25)


@pytest.fixture(scope="module")
def fork():
    tree = symmetric_bifurcation()
    return tree, mesh_from_tree(tree, voxel_mm=0.4)


def _labels(tree, mesh, T):
    render = Renderer(mesh, INTR, PLAIN).render(T)
    c = branch_at(tree, T[:3, 3])
    return render, lumen_boxes(render, tree, c, tree[c].radius_start_mm)


def test_straight_tube_depth_matches_the_analytic_value(tube):
    _tree, mesh = tube
    T = T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0)  # on the axis, looking down it
    render = Renderer(mesh, INTR, PLAIN).render(T)
    rays = camera_rays(INTR)
    lateral = np.hypot(rays[:, 0], rays[:, 1])
    expected = 8.0 * rays[:, 2] / np.maximum(lateral, 1e-9)  # z where the ray meets the r = 8 wall
    side_wall = expected < 100.0  # rays that meet the side, not the far cap
    got = render.depth_mm.ravel()[side_wall]
    assert side_wall.sum() > 5000
    assert np.median(np.abs(got - expected[side_wall]) / expected[side_wall]) < 0.01
    assert np.percentile(np.abs(got - expected[side_wall]) / expected[side_wall], 99) < 0.04


def test_a_straight_tube_gives_one_centred_box(tube):
    tree, mesh = tube
    _render, boxes = _labels(tree, mesh, T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0))
    assert len(boxes) == 1 and boxes[0].branch_id == 0
    cx, cy = boxes[0].centre
    assert abs(cx - 64) < 3 and abs(cy - 64) < 3


def test_a_camera_turned_toward_the_wall_sees_the_lumen_off_centre_the_other_way(tube):
    tree, mesh = tube
    # Yaw right: body y is camera x (right); theta bends the forward axis toward +y.
    T = T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, np.radians(20))
    _render, boxes = _labels(tree, mesh, T)
    assert len(boxes) == 1
    cx, cy = boxes[0].centre
    assert cx < 64 - 15  # the lumen moves left when the camera turns right
    assert abs(cy - 64) < 4
    # Pitch the camera up about its own x axis: the lumen drops toward the bottom of the image.
    T = T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0)
    T[:3, :3] = T[:3, :3] @ rot_x(np.radians(20))
    _render, boxes = _labels(tree, mesh, T)
    assert boxes[0].centre[1] > 64 + 15 and abs(boxes[0].centre[0] - 64) < 4


def test_a_symmetric_bifurcation_seen_from_the_parent_gives_two_boxes_left_and_right(fork):
    tree, mesh = fork
    _render, boxes = _labels(tree, mesh, T_world_cam_from_state(np.array([30.0, 0, 0]), 0.0, 0.0))
    assert [b.branch_id for b in boxes] == [1, 2]  # child 1 goes to -y: image left
    (l_cx, l_cy), (r_cx, r_cy) = boxes[0].centre, boxes[1].centre
    assert l_cx < 64 < r_cx
    assert abs((64 - l_cx) - (r_cx - 64)) < 4  # mirror images of each other
    assert abs(l_cy - 64) < 4 and abs(r_cy - 64) < 4


def test_the_image_looks_like_bronchoscopy(fork):
    _tree, mesh = fork
    render = Renderer(mesh, INTR, Appearance()).render(T_world_cam_from_state(np.array([30.0, 0, 0]), 0, 0))
    image = render.image_bgr.astype(float)
    b, g, r = image[..., 0].mean(), image[..., 1].mean(), image[..., 2].mean()
    assert r > g > b * 0.8  # pink to orange-red mucosa
    near = render.ray_mm < np.percentile(render.ray_mm, 20)
    far = render.ray_mm > np.percentile(render.ray_mm, 95)
    assert image[near].mean() > 2.5 * image[far].mean()  # strong falloff: dark distal lumens


def test_the_phantom_look_is_smooth_with_fewer_corners_to_track(fork):
    _tree, mesh = fork
    T = T_world_cam_from_state(np.array([30.0, 0, 0]), 0, 0)
    looks = {}
    for name, app in (("default", Appearance()), ("phantom", PHANTOM)):
        image = Renderer(mesh, INTR, dataclasses.replace(app, noise_sigma=0.0)).render(T).image_bgr
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners = cv2.goodFeaturesToTrack(gray, 200, 0.01, 5)
        looks[name] = (cv2.Laplacian(gray, cv2.CV_64F).var(), 0 if corners is None else len(corners))
    # Texture-poor walls: far less fine detail, and fewer corners for a tracker to hold on to.
    assert looks["phantom"][0] < 0.5 * looks["default"][0]
    assert looks["phantom"][1] < looks["default"][1]
    assert look_named("phantom") is PHANTOM and set(LOOKS) == {"default", "phantom"}
    with pytest.raises(ConfigError, match="look 'glass': one of default, phantom"):
        look_named("glass")


def test_motion_blur_and_noise_change_the_image_and_only_when_asked(tube):
    _tree, mesh = tube
    T0 = T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0)
    T1 = T0.copy()
    T1[:3, :3] = T1[:3, :3] @ rot_z(0.05)
    sharp = Renderer(mesh, INTR, PLAIN).render(T1, previous_T_world_cam=T0).image_bgr
    blurred = Renderer(mesh, INTR, dataclasses.replace(PLAIN, blur=1.5)).render(T1, previous_T_world_cam=T0)
    assert np.abs(sharp.astype(int) - blurred.image_bgr.astype(int)).mean() > 0.5
    again = Renderer(mesh, INTR, PLAIN).render(T1, previous_T_world_cam=T0).image_bgr
    assert np.array_equal(sharp, again)


def test_a_loaded_mesh_renders(tmp_path):
    import trimesh

    tube = trimesh.creation.cylinder(radius=8.0, height=100.0, sections=64)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    tube.apply_translation([50.0, 0, 0])
    tube.export(tmp_path / "tube.ply")
    mesh = load_surface(tmp_path / "tube.ply")
    render = Renderer(mesh, INTR, PLAIN).render(T_world_cam_from_state(np.array([10.0, 0, 0]), 0.0, 0.0))
    assert (render.depth_mm > 0).mean() > 0.99
    assert render.image_bgr.mean() > 20
    boxes = lumen_boxes(render, None, None, 8.0)
    assert len(boxes) == 1 and boxes[0].branch_id == -1


def test_a_strided_render_is_the_exact_one_interpolated(fork):
    """Ray stride 2 (the live source's): a quarter of the rays, the shading resized to the image. The
    frame stays close to the exact one and its truth maps are the exact truth at each block's ray."""
    _tree, mesh = fork
    T = T_world_cam_from_state(np.array([30.0, 0, 0]), 0.0, np.radians(8))
    look = Appearance(blur=0.0)  # noise on: the same draws in both, so it cancels
    exact = Renderer(mesh, INTR, look).render(T, np.random.default_rng(1))
    strided_renderer = Renderer(mesh, INTR, look, ray_stride=2)
    strided = strided_renderer.render(T, np.random.default_rng(1))
    assert strided.image_bgr.shape == exact.image_bgr.shape and strided.depth_mm.shape == exact.depth_mm.shape
    assert cv2.PSNR(exact.image_bgr, strided.image_bgr) > 30.0
    assert not np.array_equal(exact.image_bgr, strided.image_bgr)  # it is not the exact render
    # Each 2x2 block holds the depth along its centre's ray, the same in all four pixels.
    hits, _dirs = strided_renderer.cast(T)
    centre_depth = np.where(hits.hit, hits.t * strided_renderer.rays_cam[:, 2], 0.0).reshape(64, 64)
    np.testing.assert_allclose(strided.depth_mm[::2, ::2], centre_depth, rtol=1e-6)
    np.testing.assert_array_equal(strided.depth_mm[1::2, 1::2], strided.depth_mm[::2, ::2])
    np.testing.assert_array_equal(strided.branch[::2, 1::2], strided.branch[::2, ::2])
    close = np.abs(strided.depth_mm - exact.depth_mm) <= 0.05 * exact.depth_mm + 0.1
    assert close.mean() > 0.9


def test_a_ray_stride_that_does_not_divide_the_image_is_refused(fork):
    _tree, mesh = fork
    with pytest.raises(ConfigError, match="ray stride 3"):
        Renderer(mesh, INTR, PLAIN, ray_stride=3)
    with pytest.raises(ConfigError, match="ray stride 0"):
        Renderer(mesh, INTR, PLAIN, ray_stride=0)


def test_stride_one_rays_are_one_per_pixel_and_stride_two_rays_pass_through_block_centres():
    one, two = camera_rays(INTR), camera_rays(INTR, 2)
    assert one.shape == (128 * 128, 3) and two.shape == (64 * 64, 3)
    # The ray of block (0, 0) goes through pixel (0.5, 0.5), half-way between the block's pixels.
    x, y = two[0, :2] / two[0, 2]
    assert x == pytest.approx((0.5 - INTR.cx) / INTR.fx) and y == pytest.approx((0.5 - INTR.cy) / INTR.fy)
