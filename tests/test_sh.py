"""Real spherical harmonics (`gsplat_jax.sh`): hand values, orthonormality, clamp, counts."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gsplat_jax import sh

eval_sh = jax.jit(sh.eval_sh, static_argnums=0)  # op-by-op dispatch is slow on CPU


def _sphere_quadrature(n_mu=10, n_phi=20):
    """Directions [M, 3] and weights [M] that integrate polynomials of degree <= 19 in
    cos(theta) times trigonometric polynomials of degree < 20 in phi exactly over S^2."""
    mu, w_mu = np.polynomial.legendre.leggauss(n_mu)
    phi = 2 * np.pi * np.arange(n_phi) / n_phi
    mu, phi = np.meshgrid(mu, phi, indexing="ij")
    r = np.sqrt(1 - mu**2)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), mu], -1).reshape(-1, 3)
    weights = np.repeat(w_mu, n_phi) * (2 * np.pi / n_phi)
    return dirs, weights


def test_num_bases_and_degree_from_bases():
    assert [sh.num_sh_bases(d) for d in range(4)] == [1, 4, 9, 16]
    assert [sh.sh_degree_from_bases(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    for bad in (0, 2, 10, 15, 25):
        with pytest.raises(ValueError):
            sh.sh_degree_from_bases(bad)


def test_degree0_is_c0_times_dc_plus_half():
    rng = np.random.default_rng(0)
    coeffs = jnp.asarray(rng.normal(size=(7, 16, 3)), jnp.float32)
    dirs = jnp.asarray(rng.normal(size=(7, 3)), jnp.float32)
    out = eval_sh(0, coeffs, dirs)  # extra coefficients are ignored
    np.testing.assert_allclose(out, np.maximum(sh.C0 * coeffs[:, 0] + 0.5, 0.0), rtol=1e-6)
    assert sh.C0 == pytest.approx(1 / (2 * math.sqrt(math.pi)))
    rgb = jnp.asarray([[0.1, 0.5, 0.9]])
    np.testing.assert_allclose(sh.sh0_to_rgb(sh.rgb_to_sh0(rgb)), rgb, rtol=1e-6)
    np.testing.assert_allclose(eval_sh(0, sh.rgb_to_sh0(rgb)[:, None], dirs[:1]), rgb,
                               rtol=1e-6)  # fmt: skip


def test_degree1_axis_directions():
    c1 = sh.C1
    assert c1 == pytest.approx(math.sqrt(3 / (4 * math.pi)))
    dirs = jnp.asarray([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0]], jnp.float32)
    expected = np.array(  # (C0, -C1 y, C1 z, -C1 x)
        [[sh.C0, 0, 0, -c1], [sh.C0, -c1, 0, 0], [sh.C0, 0, c1, 0], [sh.C0, 0, 0, c1]]
    )
    np.testing.assert_allclose(sh.sh_basis(1, dirs), expected, rtol=1e-6, atol=1e-7)


def test_degree2_and_3_hand_values():
    """At d = (1, 2, 2) / 3 every basis function of bands 2 and 3 is nonzero: the closed-form
    constants (Inria's sign convention) times the polynomials' values worked out by hand, so a
    sign or constant wrong anywhere fails (orthonormality and the addition theorem cannot see
    signs)."""
    pi = math.pi
    a, b = math.sqrt(15 / pi) / 2, math.sqrt(5 / pi) / 4  # band 2
    c, e, f, g = (math.sqrt(35 / (2 * pi)) / 4, math.sqrt(105 / pi) / 2,
                  math.sqrt(21 / (2 * pi)) / 4, math.sqrt(7 / pi) / 4)  # fmt: skip
    # x = 1/3, y = z = 2/3: xy = 2/9, yz = 4/9, 2zz - xx - yy = 3/9, xz = 2/9, xx - yy = -3/9;
    # y(3xx - yy) = -2/27, xyz = 4/27, y(4zz - xx - yy) = 22/27, z(2zz - 3xx - 3yy) = -14/27,
    # x(4zz - xx - yy) = 11/27, z(xx - yy) = -6/27, x(xx - 3yy) = -11/27.
    band2 = [a * 2 / 9, -a * 4 / 9, b * 3 / 9, -a * 2 / 9, a / 2 * -3 / 9]
    band3 = [-c * -2 / 27, e * 4 / 27, -f * 22 / 27, g * -14 / 27, -f * 11 / 27,
             e / 2 * -6 / 27, -c * -11 / 27]  # fmt: skip
    basis = np.asarray(sh.sh_basis(3, jnp.asarray([[1.0, 2.0, 2.0]]) / 3.0))[0]
    np.testing.assert_allclose(basis[4:9], band2, rtol=1e-5)
    np.testing.assert_allclose(basis[9:16], band3, rtol=1e-5)


def test_eval_sh_normalises_directions_and_handles_zero():
    rng = np.random.default_rng(1)
    coeffs = jnp.asarray(rng.normal(0, 0.3, (5, 16, 3)), jnp.float32)
    dirs = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    np.testing.assert_allclose(
        eval_sh(3, coeffs, 7.0 * dirs), eval_sh(3, coeffs, dirs), rtol=1e-5, atol=1e-6
    )
    zero = eval_sh(3, coeffs, jnp.zeros((5, 3)))
    np.testing.assert_allclose(zero, eval_sh(0, coeffs, dirs), rtol=1e-6)
    with pytest.raises(ValueError):
        eval_sh(3, coeffs[:, :9], dirs)


def test_basis_is_orthonormal_on_the_sphere():
    dirs, weights = _sphere_quadrature()
    basis = np.asarray(sh.sh_basis(3, jnp.asarray(dirs, jnp.float32)), np.float64)  # [M, 16]
    gram = basis.T @ (weights[:, None] * basis)
    np.testing.assert_allclose(gram, np.eye(16), atol=1e-5)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_addition_theorem(degree):
    """sum_m Y_lm(d)^2 = (2l + 1) / (4 pi) for every direction: each band is a whole,
    correctly normalised irreducible set (this pins the magnitudes of the degree 2 and 3
    constants, not their signs: test_degree2_and_3_hand_values does)."""
    dirs = np.random.default_rng(2).normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    basis = np.asarray(sh.sh_basis(degree, jnp.asarray(dirs, jnp.float32)), np.float64)
    for band in range(degree + 1):
        total = np.sum(basis[:, band**2 : (band + 1) ** 2] ** 2, axis=1)
        np.testing.assert_allclose(total, (2 * band + 1) / (4 * np.pi), rtol=1e-5)


def test_clamp_at_zero_and_its_gradient():
    coeffs = jnp.zeros((2, 4, 3)).at[0, 0].set(-10.0).at[1, 0].set(1.0)
    dirs = jnp.asarray([[0.0, 0.0, 1.0]] * 2)
    out = eval_sh(1, coeffs, dirs)
    np.testing.assert_array_equal(out[0], 0.0)
    np.testing.assert_allclose(out[1], sh.C0 + 0.5, rtol=1e-6)
    grad = jax.jit(jax.grad(lambda c: jnp.sum(eval_sh(1, c, dirs))))(coeffs)
    np.testing.assert_array_equal(grad[0], 0.0)  # clamped: no gradient
    np.testing.assert_allclose(grad[1, :, 0], [sh.C0, 0.0, sh.C1, 0.0], atol=1e-7)
