"""EWA projection (`gsplat_jax.projection`) against hand-computed values.

Camera for the hand cases: identity pose, fx = 50, fy = 60, cx = 20, cy = 15, a 40 x 30 image.
Then tan_fovx = 0.4, tan_fovy = 0.25, and the Jacobian clamp limits on x/z are
-(20/50 + 0.12) = -0.52 and (40 - 20)/50 + 0.12 = 0.52.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gsplat_jax import projection

W, H = 40, 30
FX, FY, CX, CY = 50.0, 60.0, 20.0, 15.0
K = jnp.asarray([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]], jnp.float32)
EYE = jnp.eye(4, dtype=jnp.float32)
EPS2D = 0.3

# Jitted once per shape: op-by-op dispatch of the projection costs seconds on CPU.
project = jax.jit(
    projection.project,
    static_argnums=(6, 7),
    static_argnames=("near_plane", "far_plane", "eps2d", "antialiased"),
)


def _project(means, scales, opacities, quats=None, viewmat=EYE, **kwargs):
    means = jnp.asarray(means, jnp.float32).reshape(-1, 3)
    n = means.shape[0]
    scales = jnp.broadcast_to(jnp.asarray(scales, jnp.float32).reshape(-1, 1), (n, 3))
    if quats is None:
        quats = jnp.tile(jnp.asarray([1.0, 0.0, 0.0, 0.0]), (n, 1))
    opacities = jnp.broadcast_to(jnp.asarray(opacities, jnp.float32), (n,))
    return project(
        means, jnp.asarray(quats, jnp.float32), scales, opacities, viewmat, K, W, H, **kwargs
    )


def _extent(opacity):
    return min(3.33, math.sqrt(2.0 * math.log(255.0 * opacity)))  # gsplat: extend = 3.33f


# ------------------------------------------------------------------------- rotations


def test_quat_to_rotmat_90_degrees_about_z():
    s = math.sqrt(0.5)
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    r = projection.quat_to_rotmat(jnp.asarray([s, 0.0, 0.0, s]))
    np.testing.assert_allclose(r, expected, atol=1e-6)
    np.testing.assert_allclose(r @ jnp.asarray([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-6)
    # Unnormalised and sign-flipped quaternions give the same rotation.
    np.testing.assert_allclose(
        projection.quat_to_rotmat(jnp.asarray([2.5 * s, 0.0, 0.0, 2.5 * s])), expected, atol=1e-6
    )
    np.testing.assert_allclose(
        projection.quat_to_rotmat(jnp.asarray([-s, 0.0, 0.0, -s])), expected, atol=1e-6
    )


def test_quat_to_rotmat_random_is_a_rotation_and_matches_scipy():
    q = np.random.default_rng(0).normal(size=(16, 4)) * 3.0
    r = np.asarray(projection.quat_to_rotmat(jnp.asarray(q, jnp.float32)), np.float64)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-5)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is scalar-last
    np.testing.assert_allclose(r, expected, atol=1e-5)


def test_covariances_are_r_s2_rt():
    rng = np.random.default_rng(1)
    q, s = rng.normal(size=(8, 4)), rng.uniform(0.1, 2.0, (8, 3))
    cov = projection.covariances(jnp.asarray(q, jnp.float32), jnp.asarray(s, jnp.float32))
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    expected = r @ (s[:, :, None] ** 2 * np.swapaxes(r, -1, -2))
    np.testing.assert_allclose(cov, expected, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ on-axis hand case


@pytest.mark.parametrize("opacity", [0.9, 0.02])
def test_on_axis_isotropic_gaussian(opacity):
    z, s = 4.0, 0.2
    quat = np.random.default_rng(2).normal(size=(1, 4))  # isotropic: any rotation
    p = _project([0.0, 0.0, z], s, opacity, quats=quat)
    a = (FX * s / z) ** 2 + EPS2D  # 6.55
    c = (FY * s / z) ** 2 + EPS2D  # 9.3
    np.testing.assert_allclose(p.means2d[0], [CX, CY], atol=1e-5)
    np.testing.assert_allclose(p.depths[0], z, rtol=1e-6)
    np.testing.assert_allclose(p.covars2d[0], [a, 0.0, c], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(p.conics[0], [1 / a, 0.0, 1 / c], rtol=1e-5, atol=1e-6)
    extent = _extent(opacity)
    assert extent == pytest.approx(3.2972 if opacity == 0.9 else 1.8051, abs=1e-4)
    np.testing.assert_allclose(p.extents[0], extent, rtol=1e-5)
    expected_radii = [math.ceil(extent * math.sqrt(a)), math.ceil(extent * math.sqrt(c))]
    assert expected_radii == ([9, 11] if opacity == 0.9 else [5, 6])
    np.testing.assert_array_equal(p.radii[0], expected_radii)
    assert bool(p.valid[0])
    np.testing.assert_allclose(p.opacities[0], opacity)


def test_conic_is_inverse_of_covariance():
    rng = np.random.default_rng(3)
    n = 12
    means = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(2, 6, n)], 1)
    p = project(
        jnp.asarray(means, jnp.float32), jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
        jnp.asarray(rng.uniform(0.05, 0.5, (n, 3)), jnp.float32), jnp.full((n,), 0.5), EYE, K,
        W, H,
    )  # fmt: skip
    a, b, c = (np.asarray(p.covars2d[:, i], np.float64) for i in range(3))
    ca, cb, cc = (np.asarray(p.conics[:, i], np.float64) for i in range(3))
    cov = np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)
    conic = np.stack([np.stack([ca, cb], -1), np.stack([cb, cc], -1)], -2)
    np.testing.assert_allclose(cov @ conic, np.broadcast_to(np.eye(2), cov.shape), atol=1e-4)


def test_general_pose_matches_numpy_ewa():
    """Rotated, translated camera and an anisotropic Gaussian: means2d, depth and the 2D
    covariance J W Sigma W^T J^T + eps2d computed independently in float64."""
    rng = np.random.default_rng(4)
    rot = Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix()
    t = np.array([0.1, -0.2, 3.0])
    viewmat = np.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = rot, t
    cam = np.array([0.3, -0.2, 4.0])  # inside the frustum (x/z, y/z within the clamp)
    mean = rot.T @ (cam - t)
    q, s = rng.normal(size=4), np.array([0.3, 0.1, 0.05])
    sigma = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix() @ np.diag(s**2)
    sigma = sigma @ Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix().T
    x, y, z = cam
    jac = np.array([[FX / z, 0, -FX * x / z**2], [0, FY / z, -FY * y / z**2]])
    cov2d = jac @ rot @ sigma @ rot.T @ jac.T + EPS2D * np.eye(2)
    p = project(
        jnp.asarray(mean[None], jnp.float32), jnp.asarray(q[None], jnp.float32),
        jnp.asarray(s[None], jnp.float32), jnp.asarray([0.8]), jnp.asarray(viewmat, jnp.float32),
        K, W, H,
    )  # fmt: skip
    np.testing.assert_allclose(p.means2d[0], [FX * x / z + CX, FY * y / z + CY], rtol=1e-5)
    np.testing.assert_allclose(p.depths[0], z, rtol=1e-5)
    np.testing.assert_allclose(
        p.covars2d[0], [cov2d[0, 0], cov2d[0, 1], cov2d[1, 1]], rtol=1e-4, atol=1e-5
    )
    # The same through the `covars` argument.
    p2 = project(
        jnp.asarray(mean[None], jnp.float32), None, None, jnp.asarray([0.8]),
        jnp.asarray(viewmat, jnp.float32), K, W, H, covars=jnp.asarray(sigma[None], jnp.float32),
    )  # fmt: skip
    np.testing.assert_allclose(p2.covars2d, p.covars2d, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(p2.radii, p.radii)


# -------------------------------------------------------------------------- culling


def test_near_and_far_culling():
    zs = [-1.0, 0.0, 0.005, 0.02, 5.0, 11.0]
    p = _project([[0.0, 0.0, z] for z in zs], 0.01, 0.9, far_plane=10.0)
    np.testing.assert_array_equal(p.valid, [False, False, False, True, True, False])
    np.testing.assert_array_equal(p.radii[~p.valid], 0)
    assert np.all(np.isfinite(p.means2d)) and np.all(np.isfinite(p.conics))


def test_low_opacity_is_culled():
    p = _project([[0.0, 0.0, 4.0]] * 3, 0.2, jnp.asarray([0.5, 1.0 / 255.0, 0.003]))
    np.testing.assert_array_equal(p.valid, [True, False, False])


def test_off_screen_culling_at_the_box_edge():
    """s = 0.04 at z = 4: a = (50 * 0.04 / 4)^2 + 0.3 = 0.55, rx = ceil(3 sqrt(0.55)) = 3.
    A box that reaches past the image edge by half a pixel is kept, one that misses it by
    half a pixel is culled."""
    z = 4.0
    us = [-2.5, -3.5, W + 2.5, W + 3.5]
    means = [[(u - CX) * z / FX, 0.0, z] for u in us]
    p = _project(means, 0.04, 0.9)
    np.testing.assert_array_equal(p.radii[:, 0], [3, 0, 3, 0])
    np.testing.assert_array_equal(p.valid, [True, False, True, False])
    # Likewise vertically: ry = ceil(3 sqrt((60 * 0.04 / 4)^2 + 0.3)) = ceil(3 * 0.812) = 3.
    vs = [-2.5, -3.5, H + 2.5, H + 3.5]
    p = _project([[0.0, (v - CY) * z / FY, z] for v in vs], 0.04, 0.9)
    np.testing.assert_array_equal(p.valid, [True, False, True, False])


def test_jacobian_uses_clamped_x_over_z():
    """x/z = 2 is far outside the clamp limit 0.52: the covariance uses tx = 0.52 z, the
    centre is not clamped."""
    z, s = 4.0, 0.5
    p = _project([2.0 * z, 0.0, z], s, 0.9)
    lim = (W - CX) / FX + 0.3 * (0.5 * W / FX)
    assert lim == pytest.approx(0.52)
    base = (FX * s / z) ** 2
    np.testing.assert_allclose(p.covars2d[0, 0], base * (1 + lim**2) + EPS2D, rtol=1e-5)
    assert abs(float(p.covars2d[0, 0]) - (base * (1 + 2.0**2) + EPS2D)) > 1.0  # unclamped
    np.testing.assert_allclose(p.covars2d[0, 2], (FY * s / z) ** 2 + EPS2D, rtol=1e-5)
    np.testing.assert_allclose(p.means2d[0], [FX * 2.0 + CX, CY], rtol=1e-6)
    # Negative side: limit cx / fx + 0.12 = 0.52 as well; y side: (30 - 15)/60 + 0.075.
    p = _project([[-2.0 * z, 0.0, z], [0.0, 3.0 * z, z]], s, 0.9)
    np.testing.assert_allclose(p.covars2d[0, 0], base * (1 + 0.52**2) + EPS2D, rtol=1e-5)
    lim_y = (H - CY) / FY + 0.3 * (0.5 * H / FY)
    np.testing.assert_allclose(
        p.covars2d[1, 2], (FY * s / z) ** 2 * (1 + lim_y**2) + EPS2D, rtol=1e-5
    )


# ---------------------------------------------------------------------- antialiasing


def test_antialiased_compensation():
    z, s, o = 4.0, 0.2, 0.9
    p = _project([0.0, 0.0, z], s, o, antialiased=True)
    det_orig = (FX * s / z) ** 2 * (FY * s / z) ** 2  # 56.25
    det = ((FX * s / z) ** 2 + EPS2D) * ((FY * s / z) ** 2 + EPS2D)  # 60.915
    comp = math.sqrt(det_orig / det)
    assert comp == pytest.approx(0.96095, abs=1e-5)
    np.testing.assert_allclose(p.opacities[0], o * comp, rtol=1e-5)
    # The covariance and conic are those of classic mode.
    classic = _project([0.0, 0.0, z], s, o)
    np.testing.assert_allclose(p.conics, classic.conics)
    # The extent uses the compensated opacity: 0.02 * comp -> sqrt(2 ln(255 * 0.0192)).
    p = _project([0.0, 0.0, z], s, 0.02, antialiased=True)
    np.testing.assert_allclose(p.extents[0], _extent(0.02 * comp), rtol=1e-5)
    # A sub-pixel Gaussian is compensated to ~0 opacity and culled.
    p = _project([0.0, 0.0, z], 1e-4, 0.9, antialiased=True)
    assert float(p.opacities[0]) < 1e-3 and not bool(p.valid[0])


def test_gradients_are_finite_with_culled_gaussians():
    means = jnp.asarray([[0.0, 0.0, 4.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [50.0, 0, 1.0]])
    n = means.shape[0]

    def loss(means, scales, viewmat, k):
        p = projection.project(
            means, jnp.tile(jnp.asarray([1.0, 0.2, 0, 0]), (n, 1)), scales,
            jnp.full((n,), 0.9), viewmat, k, W, H, antialiased=True,
        )  # fmt: skip
        keep = p.valid[:, None]
        return (
            jnp.sum(jnp.where(keep, p.means2d, 0.0))
            + jnp.sum(jnp.where(keep, p.conics, 0.0))
            + jnp.sum(jnp.where(p.valid, p.opacities * p.depths, 0.0))
        )

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(means, jnp.full((n, 3), 0.1), EYE, K)
    for g in grads:
        assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(grads[0][1:], 0.0)
