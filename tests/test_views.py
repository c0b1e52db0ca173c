"""Orbit cameras and patching (`orchard.views`): the paper's grid size, every camera aimed at the
tree, patch corners of the paper's photos, and patch intrinsics that keep a point's pixel."""

from __future__ import annotations

import numpy as np
import pytest

from gsplat_jax import camera as camera_lib
from gsplat_jax.camera import Camera
from orchard import views

TREE = np.asarray([1.5, -0.3, 1.4])


def _small_grid():
    c = views.default_config()
    c.height_steps, c.roll_steps, c.pitch_steps, c.yaw_steps, c.distance_steps = 2, 3, 3, 4, 2
    c.scale = 0.1
    return c


def test_paper_grid_has_4032_views_a_tree():
    config = views.default_config()
    params = views.orbit_parameters(config)
    assert params.shape == (4032, 5)
    for k, values in enumerate(
        [(-0.5, 0.1, 0.7), np.linspace(-90, 90, 7), (-45, 0, 45), np.arange(32) * 11.25, (2.7, 3.2)]
    ):
        np.testing.assert_allclose(np.unique(params[:, k]), np.sort(values), atol=1e-9)
    poses, K, w, h = views.orbit_cameras(TREE, config)
    assert poses.shape == (4032, 4, 4) and (w, h) == (1300, 1300)
    np.testing.assert_allclose(K, [[4043.2312, 0, 650], [0, 4043.2312, 650], [0, 0, 1]], atol=1e-3)


def test_every_orbit_camera_looks_at_the_tree():
    config = _small_grid()
    params = views.orbit_parameters(config)
    poses, K, w, h = views.orbit_cameras(TREE, config)
    assert len(poses) == 2 * 3 * 3 * 4 * 2 and (w, h) == (130, 130)
    for pose, (height, roll, pitch, yaw, dist) in zip(poses, params, strict=True):
        rot = pose[:3, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        aim = TREE + [0.0, 0.0, height]
        uv, z = camera_lib.project_points(camera_lib.transform_points(aim, pose), K)
        np.testing.assert_allclose(uv, [w / 2, h / 2], atol=1e-3)  # whatever the roll
        assert z == pytest.approx(dist)
        # Viewing direction: pitch > 0 looks down, yaw is its azimuth.
        forward = rot[2]
        p, y = np.radians(pitch), np.radians(yaw)
        np.testing.assert_allclose(
            forward, [np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), -np.sin(p)], atol=1e-6
        )
        # Roll: the image x axis is turned by `roll` about the optical axis from horizontal.
        right0 = np.cross(forward, [0.0, 0.0, 1.0])
        right0 /= np.linalg.norm(right0)
        down0 = np.cross(forward, right0)
        angle = np.degrees(np.arctan2(rot[0] @ down0, rot[0] @ right0))
        assert angle == pytest.approx(roll, abs=1e-4)


def test_paper_patch_corners():
    corners = views.patch_grid(6048, 4024, rows=4, cols=5, patch_size=1300)
    xs, ys = (0, 1187, 2374, 3561, 4748), (0, 908, 1816, 2724)
    assert corners == [(x, y) for y in ys for x in xs]
    assert max(x for x, _ in corners) + 1300 == 6048 and max(y for _, y in corners) + 1300 == 4024
    assert views.patch_grid(100, 50, 1, 2, 50) == [(0, 0), (50, 0)]
    with pytest.raises(ValueError, match="does not fit"):
        views.patch_grid(1000, 800, 2, 2, 900)


def test_patch_camera_keeps_each_points_photo_pixel():
    K = camera_lib.intrinsics(4043.0, 4040.0, 3024.3, 2011.7)
    pose = camera_lib.look_at([0.2, -3.0, 1.2], [0.0, 0.0, 1.5])
    photo = Camera(K=K, cam_from_world=pose, width=6048, height=4024)
    rng = np.random.default_rng(0)
    points = rng.uniform([-1, -1, 0.5], [1, 1, 2.5], (50, 3))
    uv_photo, _ = camera_lib.project_points(camera_lib.transform_points(points, pose), K)
    for x0, y0 in views.patch_grid(6048, 4024, 4, 5, 1300):
        patch = views.patch_camera(photo, x0, y0, 1300)
        assert (patch.width, patch.height) == (1300, 1300)
        pts = camera_lib.transform_points(points, patch.cam_from_world)
        uv_patch, _ = camera_lib.project_points(pts, patch.K)
        np.testing.assert_allclose(uv_patch + [x0, y0], uv_photo, atol=1e-6)
    image = np.arange(6 * 8).reshape(6, 8)
    np.testing.assert_array_equal(views.crop_image(image, 2, 1, 3), image[1:4, 2:5])
    with pytest.raises(ValueError, match="leaves"):
        views.crop_image(image, 6, 0, 3)
