"""Camera math (`gsplat_jax.camera`): look-at, projection, crop/scale intrinsics, the pytree.

Every helper is checked for numpy and jax.numpy (`xnp`), against hand-computed values where
the numbers are simple, and against its defining property (a point keeps its photo pixel
through a crop, continuous coordinates scale with the image) otherwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsplat_jax import camera
from gsplat_jax.camera import Camera

XNPS = pytest.mark.parametrize("xnp", [np, jnp], ids=["numpy", "jax"])

# (eye, target, up): generic, looking along an axis, looking steeply down, other up vectors.
LOOK_AT_CASES = [
    ((0.3, -4.0, 0.5), (0.0, 0.0, 0.3), (0.0, 0.0, 1.0)),
    ((0.0, -2.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ((1.0, 2.0, 5.0), (0.5, 1.5, 0.0), (0.0, 0.0, 1.0)),
    ((-3.0, 1.0, 2.0), (2.0, -1.0, 0.5), (0.0, 1.0, 0.0)),
    ((4.0, 4.0, -1.0), (-1.0, 0.0, 1.0), (0.3, -0.2, 0.9)),
]
K_TEST = np.asarray([[120.0, 0.0, 64.5], [0.0, 110.0, 40.25], [0.0, 0.0, 1.0]], np.float32)


def _project_world(points, cam_from_world, K, xnp=np):
    uv, z = camera.project_points(camera.transform_points(points, cam_from_world, xnp), K, xnp)
    return np.asarray(uv, np.float64), np.asarray(z, np.float64)


# ---------------------------------------------------------------------------- look_at


@XNPS
@pytest.mark.parametrize("eye,target,up", LOOK_AT_CASES)
def test_look_at_is_a_proper_rigid_transform(xnp, eye, target, up):
    m = np.asarray(camera.look_at(eye, target, up, xnp=xnp), np.float64)
    assert m.shape == (4, 4)
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])
    rot = m[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-6)
    np.testing.assert_allclose(camera.camera_center(m), eye, atol=1e-5)
    np.testing.assert_allclose(camera.camera_center(m, xnp=xnp), eye, atol=1e-5)


def test_look_at_along_up_is_refused():
    with pytest.raises(ValueError, match="parallel to up"):
        camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))


@XNPS
@pytest.mark.parametrize("eye,target,up", LOOK_AT_CASES)
def test_look_at_views_the_target_upright(xnp, eye, target, up):
    m = camera.look_at(eye, target, up, xnp=xnp)
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    eps = 0.05 * np.linalg.norm(target - eye)
    points = np.stack([target, target + eps * up, target + eps * right, target - eps * up])
    uv, z = _project_world(jnp.asarray(points) if xnp is jnp else points, m, K_TEST, xnp)
    assert np.all(z > 0)
    np.testing.assert_allclose(z[0], np.linalg.norm(target - eye), rtol=1e-5)
    np.testing.assert_allclose(uv[0], K_TEST[:2, 2], atol=1e-3)  # the principal point
    # Image-up is `up`: a point above the target is higher (smaller v), on the same column.
    assert uv[1, 1] < uv[0, 1] - 0.1 and uv[3, 1] > uv[0, 1] + 0.1
    np.testing.assert_allclose(uv[[1, 3], 0], K_TEST[0, 2], atol=1e-3)
    # x is right in the image: forward x up points right, on the same row.
    assert uv[2, 0] > uv[0, 0] + 0.1
    np.testing.assert_allclose(uv[2, 1], K_TEST[1, 2], atol=1e-3)


def test_look_at_numpy_and_jax_agree():
    for eye, target, up in LOOK_AT_CASES:
        a = camera.look_at(eye, target, up, xnp=np)
        b = camera.look_at(eye, target, up, xnp=jnp)
        assert isinstance(a, np.ndarray) and isinstance(b, jax.Array)
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_look_at_along_y_hand_values():
    """Eye on -y looking at the origin, up = +z: camera x = world x, y = -world z, z = world y."""
    m = camera.look_at((0.0, -2.0, 0.0), (0.0, 0.0, 0.0))
    expected = np.array(
        [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 2.0], [0, 0, 0, 1]]
    )
    np.testing.assert_allclose(m, expected, atol=1e-7)


# ------------------------------------------------------------ transform / project points

# A 90 degree turn about z (x -> y) and a translation (1, 2, 3).
POSE = np.array(
    [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]]
)
K_HAND = np.array([[100.0, 0.0, 50.0], [0.0, 200.0, 40.0], [0.0, 0.0, 1.0]])


@XNPS
def test_transform_and_project_hand_values(xnp):
    points = xnp.asarray([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [2.0, -1.0, -1.0]])
    cam = camera.transform_points(points, xnp.asarray(POSE), xnp=xnp)
    # R p + t: (1,0,0) -> (0,1,0) + t; (0,0,1) -> (0,0,1) + t; (2,-1,-1) -> (1,2,-1) + t.
    expected_cam = np.array([[1.0, 3.0, 3.0], [1.0, 2.0, 4.0], [2.0, 4.0, 2.0]])
    np.testing.assert_allclose(cam, expected_cam, atol=1e-6)
    uv, z = camera.project_points(cam, xnp.asarray(K_HAND), xnp=xnp)
    # u = 100 x / z + 50, v = 200 y / z + 40.
    expected_uv = np.array([[100 / 3 + 50, 240.0], [75.0, 140.0], [150.0, 440.0]])
    np.testing.assert_allclose(uv, expected_uv, rtol=1e-6)
    np.testing.assert_allclose(z, [3.0, 4.0, 2.0], rtol=1e-6)


def test_transform_and_project_numpy_and_jax_agree_on_batches():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(2, 5, 3)) + [0.0, 0.0, 6.0]
    pose = camera.look_at((0.5, -0.3, -1.0), (0.0, 0.2, 5.0), up=(0.0, -1.0, 0.0))
    cam_np = camera.transform_points(points, pose)
    cam_jnp = camera.transform_points(jnp.asarray(points), jnp.asarray(pose), xnp=jnp)
    assert cam_np.shape == cam_jnp.shape == (2, 5, 3)
    np.testing.assert_allclose(cam_np, cam_jnp, rtol=1e-5, atol=1e-5)
    uv_np, z_np = camera.project_points(cam_np, K_TEST)
    uv_jnp, z_jnp = camera.project_points(cam_jnp, jnp.asarray(K_TEST), xnp=jnp)
    assert uv_np.shape == uv_jnp.shape == (2, 5, 2) and z_np.shape == (2, 5)
    np.testing.assert_allclose(uv_np, uv_jnp, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(z_np, z_jnp, rtol=1e-5)


@XNPS
def test_project_points_at_zero_depth_is_finite(xnp):
    uv, z = camera.project_points(xnp.asarray([[0.5, -0.5, 0.0]]), xnp.asarray(K_HAND), xnp=xnp)
    assert np.all(np.isfinite(np.asarray(uv))) and float(z[0]) == 0.0


# ------------------------------------------------------------------- crop / scale K


@XNPS
def test_crop_keeps_the_photo_pixel(xnp):
    rng = np.random.default_rng(1)
    points = rng.uniform([-1, -1, 2], [1, 1, 5], (20, 3))
    K = camera.intrinsics(120.0, 110.0, 64.5, 40.25, xnp=xnp)
    x0, y0 = 37, 12
    K_crop = camera.crop_intrinsics(K, x0, y0, xnp=xnp)
    np.testing.assert_allclose(K_crop, [[120.0, 0, 27.5], [0, 110.0, 28.25], [0, 0, 1]])
    uv_photo, _ = camera.project_points(xnp.asarray(points), K, xnp=xnp)
    uv_crop, _ = camera.project_points(xnp.asarray(points), K_crop, xnp=xnp)
    np.testing.assert_allclose(np.asarray(uv_crop) + [x0, y0], uv_photo, atol=1e-4)
    np.testing.assert_array_equal(
        np.floor(np.asarray(uv_crop, np.float64) + 1e-3) + [x0, y0],
        np.floor(np.asarray(uv_photo, np.float64) + 1e-3),
    )


@XNPS
@pytest.mark.parametrize("factor", [0.5, 0.25, 2.0])
def test_scale_maps_continuous_coordinates(xnp, factor):
    """u -> factor u, so pixel areas (not pixel centres) are what scales: for a 2x downscale the
    2x2 block of photo pixels 2..3 (centres 2.5, 3.5; mean 3.0) is pixel 1 (centre 1.5)."""
    rng = np.random.default_rng(2)
    points = rng.uniform([-1, -1, 2], [1, 1, 5], (20, 3))
    K = camera.intrinsics(120.0, 110.0, 64.5, 40.25, xnp=xnp)
    K_scaled = camera.scale_intrinsics(K, factor, xnp=xnp)
    uv, _ = camera.project_points(xnp.asarray(points), K, xnp=xnp)
    uv_scaled, _ = camera.project_points(xnp.asarray(points), K_scaled, xnp=xnp)
    np.testing.assert_allclose(uv_scaled, factor * np.asarray(uv), rtol=1e-5, atol=1e-4)

    # The ray through photo coordinate (s, s), the centre of the photo pixels that make up
    # scaled pixel (1, 1), hits that pixel's centre (1.5, 1.5) in the scaled image.
    s = 1.5 / factor
    ray = np.array([(s - 64.5) / 120.0, (s - 40.25) / 110.0, 1.0]) * 3.0
    uv_ray, _ = camera.project_points(xnp.asarray(ray[None]), K_scaled, xnp=xnp)
    np.testing.assert_allclose(uv_ray[0], [1.5, 1.5], atol=1e-4)


def test_scale_hand_values():
    K = camera.intrinsics(100.0, 80.0, 32.0, 24.0)
    np.testing.assert_allclose(
        camera.scale_intrinsics(K, 0.5), [[50.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]]
    )


# -------------------------------------------------------------------------- the pytree


def _camera(width=40, height=30, eye=(0.3, -4.0, 0.5)):
    return Camera(
        K=jnp.asarray(camera.intrinsics(36.0, 38.0, width / 2, height / 2)),
        cam_from_world=jnp.asarray(camera.look_at(eye, (0.0, 0.0, 0.3))),
        width=width,
        height=height,
    )


def test_camera_pytree_leaves_and_static_size():
    cam = _camera()
    leaves, treedef = jax.tree.flatten(cam)
    assert len(leaves) == 2
    assert leaves[0] is cam.K and leaves[1] is cam.cam_from_world
    rebuilt = jax.tree.unflatten(treedef, [2 * leaf for leaf in leaves])
    assert (rebuilt.width, rebuilt.height) == (40, 30)
    np.testing.assert_array_equal(rebuilt.K, 2 * cam.K)
    assert jax.tree.structure(_camera(width=48)) != treedef  # width lives in the treedef
    assert jax.tree.structure(_camera(eye=(1.0, -3.0, 0.0))) == treedef
    np.testing.assert_allclose(cam.center, [0.3, -4.0, 0.5], atol=1e-5)


def test_jit_over_a_camera_retraces_only_on_size_change():
    traces = []

    @jax.jit
    def principal_ray(cam: Camera):
        traces.append((cam.width, cam.height))
        assert isinstance(cam.width, int)  # static: a Python int inside the trace
        uv, z = camera.project_points(
            camera.transform_points(cam.center + cam.cam_from_world[2, :3], cam.cam_from_world),
            cam.K,
            xnp=jnp,
        )
        return uv / jnp.asarray([cam.width, cam.height]), z

    uv, z = principal_ray(_camera())
    np.testing.assert_allclose(uv, [0.5, 0.5], atol=1e-5)
    np.testing.assert_allclose(z, 1.0, atol=1e-5)
    principal_ray(_camera(eye=(1.0, -3.0, 0.0)))  # new arrays, same size: no retrace
    assert len(traces) == 1
    principal_ray(_camera(width=48))
    assert traces == [(40, 30), (48, 30)]
    principal_ray(_camera(width=48, eye=(2.0, -3.0, 1.0)))
    assert len(traces) == 2
