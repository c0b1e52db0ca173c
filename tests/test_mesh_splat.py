"""Tests of orchard.mesh_splat: Gaussians laid on the synthetic orchard's meshes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import orchard as orchard_config
from gsplat_jax import camera, rendering
from orchard import mesh_splat
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard import synthetic_world as sw


def test_rotmat_to_quat_round_trip():
    from gsplat_jax.pointcloud import quat_to_rotmat

    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(mesh_splat.rotmat_to_quat(quat_to_rotmat(q)), q, atol=1e-9)


def test_gaussians_lie_flat_on_a_square():
    """A 1 m square at z = 1: Gaussians in its plane, normal along z, covering it evenly, all
    inside it, the count bounded by max_gaussians."""
    v = np.array([[0.0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    # A tiny fruit far away (synthetic_render.Renderer needs at least one fruit slot).
    tetra = np.array([[5.0, 5, 5], [5.01, 5, 5], [5, 5.01, 5], [5, 5, 5.01]])
    fruit = dict(vertices=tetra, faces=[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
                 material=sw.FRUIT, fruit=True, center=tetra.mean(0), rotation=np.eye(3),
                 size=np.full(3, 0.01), calyx=tetra[1])  # fmt: skip
    square = dict(vertices=v, faces=[[0, 1, 2], [0, 2, 3]], material=sw.POST)
    world = sw.custom_world([square, fruit])
    rc = orchard_config.get_config().render
    g, faces = mesh_splat.mesh_to_gaussians(
        world, rc, spacing_m=0.05, sky_spacing_deg=None, return_faces=True
    )
    on_square = faces < 2
    assert np.all(faces >= 0) and 0 < np.sum(~on_square) < 20
    g = jax.tree_util.tree_map(lambda a: a[on_square], g)
    means = np.asarray(g.means)
    np.testing.assert_allclose(means[:, 2], 1.0, atol=1e-6)
    assert means[:, :2].min() >= 0 and means[:, :2].max() <= 1
    assert 300 < g.capacity < 800  # ~1 per spacing^2 = 400 after the voxel thinning
    counts, _, _ = np.histogram2d(means[:, 0], means[:, 1], bins=4, range=[[0, 1], [0, 1]])
    assert counts.min() > 0.6 * counts.mean()
    from gsplat_jax.pointcloud import quat_to_rotmat

    normals = quat_to_rotmat(np.asarray(g.quats))[:, :, 2]
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)
    scales = np.asarray(g.scales)
    np.testing.assert_allclose(scales[:, 2], 0.1 * scales[:, 0], rtol=1e-5)
    small = mesh_splat.mesh_to_gaussians(
        world, rc, spacing_m=0.05, sky_spacing_deg=None, max_gaussians=100
    )
    assert small.capacity <= 100
    np.testing.assert_allclose(np.asarray(g.sh[:, 1:]), 0.0)  # one-sided: no view term


@pytest.mark.slow
def test_mesh_splat_renders_like_the_photo():
    """Smoke orchard, first photo: PSNR against the ray-cast photo and expected depth against
    the exact depth (measured: ~22.7 dB on surface pixels, ~14.5 dB on all, ~148k Gaussians)."""
    config = orchard_config.get_config("smoke")
    world = sw.build_world(config)
    g = mesh_splat.mesh_to_gaussians(world, config.render)
    assert g.capacity < 300_000
    photo = capture.trajectory(config.capture, world.row_x, config.seed)[0]
    truth = sr.Renderer(world, config.render).render(
        photo.K, photo.cam_from_world, photo.width, photo.height
    )
    cam = camera.Camera(
        jnp.asarray(photo.K, jnp.float32), jnp.asarray(photo.cam_from_world, jnp.float32),
        photo.width, photo.height,
    )  # fmt: skip
    img, _, _ = rendering.render(g, cam, render_mode="RGB+ED", rasterize_mode="antialiased")
    img = np.asarray(img)
    err = np.mean((np.clip(img[..., :3], 0, 1) - truth.rgb / 255.0) ** 2, -1)
    hit = truth.depth > 0
    psnr_surface = -10 * np.log10(err[hit].mean())
    psnr_all = -10 * np.log10(err.mean())
    assert psnr_surface > 20.0, psnr_surface
    assert psnr_all > 12.0, psnr_all
    near = hit & (truth.depth < 4.0)
    depth_err = np.abs(img[..., 3] - truth.depth)[near]
    assert np.median(depth_err) < 0.06, np.median(depth_err)
    assert np.mean(depth_err < 0.15) > 0.75
    solid = near & np.isin(truth.material, [sw.POST, sw.FRUIT])  # large surfaces: exact
    assert np.median(np.abs(img[..., 3] - truth.depth)[solid]) < 0.03
