"""The tiled renderer (`gsplat_jax.rasterization`) against the dense reference.

Forward: every render mode, with and without backgrounds, classic and antialiased, plain and
SH colours, several tile and batch sizes. Backward: the custom VJP against plain autodiff of
the reference for every array input, and against float32 central differences. Also the
capacity machinery (eager growth, overflow under jit, retry), `render` on the pytrees, and
vmap over cameras.

Compiles dominate the run time on CPU, so the jitted functions are cached per static
configuration and shared between tests (shapes are kept identical for that reason).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gsplat_jax
from gsplat_jax import binning, projection, rasterize, rendering
from gsplat_jax import gaussians as gaussians_lib
from gsplat_jax.camera import Camera, intrinsics, look_at
from tests import dense_reference

W, H = 40, 30  # not multiples of 16 (or of 8 vertically): partial edge tiles
N = 48
ARRAYS = ("means", "quats", "scales", "opacities", "colors", "viewmat", "K")
BACKGROUND = jnp.asarray([0.2, 0.5, 0.9], jnp.float32)


# ------------------------------------------------------------------------------- scenes


def _camera(eye=(0.3, -4.0, 0.5)):
    viewmat = look_at(np.asarray(eye), np.asarray([0.0, 0.0, 0.3]), xnp=np)
    K = intrinsics(36.0, 38.0, W / 2 + 1.3, H / 2 - 0.7, xnp=np)
    return viewmat.astype(np.float64), K.astype(np.float64)


def _to_world(uvz, viewmat, K):
    """Camera-frame points given by pixel (u, v) and depth z, in world coordinates."""
    u, v, z = uvz[:, 0], uvz[:, 1], uvz[:, 2]
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    rot, t = viewmat[:3, :3], viewmat[:3, 3]
    return (cam - t) @ rot  # R^T (p - t)


def make_scene(seed=0):
    """48 Gaussians with every awkward case the renderer must handle.

    26 ordinary ones scattered over (and a little beyond) the image (two of them at the same
    centre, so with bitwise equal depths), 12 nearly opaque ones
    stacked over the same pixels (transmittance reaches 1e-4 there), and 10 special ones:
    behind the camera, inside the near plane, off screen right and top, two tiny (sub-pixel
    scales), two huge (covering the whole image), one far outside the frustum but large
    enough to reach into the image (the Jacobian's x/z clamp), and one below 1/255 opacity.
    """
    rng = np.random.default_rng(seed)
    viewmat, K = _camera()
    n_reg, n_opaque = 26, 12
    reg = np.stack(
        [rng.uniform(-5, W + 5, n_reg), rng.uniform(-5, H + 5, n_reg), rng.uniform(2, 6, n_reg)], 1
    )
    opaque = np.stack(
        [rng.normal(0.4 * W, 3, n_opaque), rng.normal(0.5 * H, 3, n_opaque),
         rng.uniform(2.5, 3.5, n_opaque)], 1,
    )  # fmt: skip
    cx, cy = K[0, 2], K[1, 2]
    special = np.array(
        [
            [cx, cy, -2.0],  # behind the camera
            [cx, cy, 0.005],  # inside the near plane
            [W + 60, cy, 3.0],  # off screen right
            [cx, -50, 3.0],  # off screen top
            [10.3, 7.7, 3.0],  # tiny
            [33.0, 20.0, 2.2],  # tiny
            [cx, cy, 3.0],  # huge
            [5.0, 25.0, 5.0],  # huge
            [cx + 1.6 * K[0, 0], cy, 3.0],  # x/z = 1.6, beyond the clamp, large
            [20.0, 10.0, 3.0],  # opacity below 1/255
        ]
    )
    special_scales = np.array([0.3, 0.3, 0.1, 0.1, 1e-4, 3e-4, 6.0, 4.0, 1.5, 0.3])
    special_opac = np.array([0.9, 0.9, 0.9, 0.9, 0.95, 0.8, 0.3, 0.6, 0.7, 0.003])
    reg[25] = reg[24]  # two coincident Gaussians: exactly tied depths (index order decides)
    uvz = np.concatenate([reg, opaque, special])
    scales = np.concatenate(
        [
            np.exp(rng.uniform(np.log(0.03), np.log(0.6), (n_reg, 3))),
            np.exp(rng.uniform(np.log(0.15), np.log(0.35), (n_opaque, 3))),
            np.repeat(special_scales[:, None], 3, 1) * rng.uniform(0.8, 1.2, (10, 3)),
        ]
    )
    opacities = np.concatenate(
        [rng.uniform(0.05, 0.99, n_reg), rng.uniform(0.9, 0.999, n_opaque), special_opac]
    )
    arrays = dict(
        means=_to_world(uvz, viewmat, K),
        quats=rng.normal(size=(N, 4)),
        scales=scales,
        opacities=opacities,
        colors=rng.uniform(0, 1, (N, 3)),
        viewmat=viewmat,
        K=K,
    )
    arrays = {k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()}
    arrays["sh"] = jnp.asarray(rng.normal(0, 0.4, (N, 16, 3)), jnp.float32)
    return arrays


def make_smooth_scene(seed=1):
    """48 large, faint Gaussians, each covering the whole image well inside its cut-off, at
    depths 5 cm apart (a swap of the depth order is a jump), so that the image is a smooth
    function of every parameter near this point (finite differences apply)."""
    rng = np.random.default_rng(seed)
    viewmat, K = _camera()
    depths = 3.0 + 0.05 * rng.permutation(N)
    uvz = np.stack([rng.uniform(12, 28, N), rng.uniform(8, 22, N), depths], 1)
    arrays = dict(
        means=_to_world(uvz, viewmat, K),
        quats=rng.normal(size=(N, 4)),
        scales=rng.uniform(3.0, 4.0, (N, 3)),
        opacities=rng.uniform(0.05, 0.1, N),
        colors=rng.uniform(0, 1, (N, 3)),
        viewmat=viewmat,
        K=K,
    )
    return {k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()}


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def _args(scene, sh=False):
    colors = scene["sh"] if sh else scene["colors"]
    return tuple(colors if k == "colors" else scene[k] for k in ARRAYS)


# ---------------------------------------------------------------------- cached functions


@functools.cache
def _reference_fn(rasterize_mode, sh_degree):
    """Jitted reference composite of RGB + depth (no background) for one configuration."""

    def fn(*args):
        return dense_reference.render_reference(
            *args, width=W, height=H, sh_degree=sh_degree, render_mode="RGB+D",
            rasterize_mode=rasterize_mode,
        )  # fmt: skip

    return jax.jit(fn)


def expected_image(rgbd, alpha, render_mode, backgrounds, diag):
    """The render of `render_mode` from the reference RGB+D composite (the mode semantics)."""
    rgb, depth = rgbd[..., :3], rgbd[..., 3:]
    if backgrounds is not None:
        rgb = rgb + (1.0 - alpha) * backgrounds
    expected_depth = depth / jnp.maximum(alpha, 1e-10) if render_mode.endswith("ED") else depth
    median, surface = diag["median"][..., None], diag["surface"][..., None]
    parts = dict(RGB=[rgb], D=[depth], ED=[expected_depth], MD=[median], SD=[surface])
    parts["RGB+D"] = parts["RGB+ED"] = [rgb, expected_depth]
    parts["RGB+MD"] = [rgb, median]
    parts["RGB+SD"] = [rgb, surface]
    return jnp.concatenate(parts[render_mode], axis=-1)


def assert_image_close(actual, expected, diag, atol=1e-4):
    """Equal within atol, except possibly at a few pixels where the 1e-4 stop can flip.

    The tiled renderer may evaluate transmittance differently from the reference's running
    product (a batch's cumulative product, a sum of logs, another association order); the two
    then round differently, and when T (1 - alpha) lands within rounding of 1e-4 one of them
    stops a Gaussian earlier. That changes the pixel by up to that Gaussian's whole weight
    (up to ~0.1 for an alpha of 0.999), so it is not an `atol` matter; it can only happen at
    pixels that stop in the reference or end with T just above 1e-4, and is rare (about the
    chance that a product of alphas lands within 1e-7 of 1e-4).
    """
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape
    assert np.all(np.isfinite(actual))
    err = np.max(np.abs(actual - expected), axis=-1)
    near_stop = np.asarray(diag["stopped"]) | (np.asarray(diag["final_T"]) <= 1.001e-4)
    bad = err > atol
    assert not np.any(bad & ~near_stop), (
        f"max error {err.max():.3g} at {np.argwhere(bad & ~near_stop)[:5].tolist()}"
    )
    assert bad.sum() <= 2, f"{bad.sum()} pixels differ at the transmittance stop"


def _rel_err(a, b):
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12)


# -------------------------------------------------------------------------- the scenes


def test_scene_has_the_awkward_cases(scene):
    _, _, diag = _reference_fn("classic", None)(*_args(scene))
    valid = np.asarray(diag["proj"].valid)
    radii = np.asarray(diag["proj"].radii)
    assert valid[:38].sum() >= 30
    # behind camera, inside near plane, off screen x2, below 1/255: culled.
    assert not valid[[38, 39, 40, 41, 47]].any()
    assert valid[[42, 43, 44, 45, 46]].all()  # tiny, huge, outside-frustum-but-large
    assert (radii[[42, 43]] <= 3).all()  # sub-pixel scales: the eps2d footprint only
    assert (radii[[44, 45]] > [W, H]).all()  # huge: boxes beyond the whole image
    assert np.asarray(diag["stopped"]).sum() >= 5  # saturated pixels
    depths = np.asarray(diag["proj"].depths)
    assert depths[24] == depths[25] and valid[24] and valid[25]
    assert np.asarray(diag["count"]).max() >= 10


def test_reference_scan_matches_float64_loop(scene):
    """The scan reference against a plain per-pixel float64 loop (checks the reference)."""
    rgbd, alpha, diag = _reference_fn("classic", None)(*_args(scene))
    p = diag["proj"]
    feats = jnp.concatenate([scene["colors"], p.depths[:, None]], axis=1)
    out64, alpha64 = dense_reference.composite_numpy(
        p.means2d, p.conics, p.opacities, p.extents, p.valid, p.depths, feats, W, H
    )
    assert_image_close(rgbd, out64, diag, atol=2e-5)
    assert_image_close(alpha, alpha64, diag, atol=2e-5)


# ---------------------------------------------------------------------------- forward

FORWARD_CASES = [
    # render_mode, rasterize_mode, backgrounds, SH colours, tile_size
    ("RGB", "classic", False, False, 16),
    ("D", "classic", True, False, 16),  # backgrounds do not touch depth
    ("ED", "antialiased", False, True, 8),
    ("RGB+D", "antialiased", True, True, 16),
    ("RGB+ED", "classic", True, False, 16),
    ("MD", "classic", False, False, 8),
    ("RGB+MD", "antialiased", True, True, 16),
    ("SD", "classic", False, False, 16),
    ("RGB+SD", "antialiased", True, True, 8),
]


@pytest.mark.parametrize("mode,rmode,with_bg,use_sh,tile_size", FORWARD_CASES)
def test_forward_matches_reference(scene, mode, rmode, with_bg, use_sh, tile_size):
    bg = BACKGROUND if with_bg else None
    sh_degree = 3 if use_sh else None
    render, alpha, info = gsplat_jax.rasterization(
        *_args(scene, use_sh), width=W, height=H, sh_degree=sh_degree, render_mode=mode,
        rasterize_mode=rmode, backgrounds=bg, tile_size=tile_size,
    )  # fmt: skip
    rgbd, ref_alpha, diag = _reference_fn(rmode, sh_degree)(*_args(scene, use_sh))
    assert render.shape == (H, W, {"RGB": 3, "D": 1, "ED": 1, "MD": 1, "SD": 1}.get(mode, 4))
    assert alpha.shape == (H, W, 1)
    assert_image_close(render, expected_image(rgbd, ref_alpha, mode, bg, diag), diag)
    assert_image_close(alpha, ref_alpha, diag)
    assert not bool(info["overflow"]) and not info["grown"]
    np.testing.assert_array_equal(info["visible"], diag["proj"].valid)
    np.testing.assert_array_equal(info["radii"], diag["proj"].radii)


# --------------------------------------------------------------------------- gradients

GRAD_CASES = {
    # name: (render_mode, rasterize_mode, sh_degree)
    "classic-RGB+ED": ("RGB+ED", "classic", None),
    "antialiased-SH3-RGB+D": ("RGB+D", "antialiased", 3),
}


@functools.cache
def _random_cotangent():
    """[H, W, 5] for the 4 (RGB+D) or 3 + 1 channels and alpha."""
    return jax.random.normal(jax.random.key(3), (H, W, 5), jnp.float32)


def _smooth_cotangent():
    """[H, W, 5] low-frequency weights: a loss that does not average the image out."""
    ys, xs = np.meshgrid(
        (np.arange(H) + 0.5) / H - 0.5, (np.arange(W) + 0.5) / W - 0.5, indexing="ij"
    )
    a = np.array([0.3, -0.2, 0.5, 0.1, -0.4])
    b = np.array([2.0, -1.0, 0.5, 1.5, 1.0])
    c = np.array([-1.0, 2.0, 1.5, -0.5, 1.0])
    return jnp.asarray(a + b * xs[..., None] + c * ys[..., None], jnp.float32)


@functools.cache
def _loss_fns(name):
    """(tiled, reference) jitted value_and_grad of sum(cot * [render, alpha]) / pixels w.r.t.
    (means, quats, scales, opacities, colors, viewmat, K, backgrounds, means2d_offset);
    `cot` [H, W, 5] is a keyword argument."""
    mode, rmode, sh_degree = GRAD_CASES[name]

    def make(render_fn, **extra):
        def loss(*args, cot):
            *arrays, bg, offset = args
            render, alpha, _ = render_fn(
                *arrays, width=W, height=H, sh_degree=sh_degree, render_mode=mode,
                rasterize_mode=rmode, backgrounds=bg, means2d_offset=offset, **extra,
            )  # fmt: skip
            out = jnp.concatenate([render, alpha], axis=-1)
            return jnp.sum(out * cot) / (H * W), out

        return jax.jit(jax.value_and_grad(loss, argnums=tuple(range(9)), has_aux=True))

    tiled = make(gsplat_jax.rasterization, capacity=1024)
    return tiled, make(dense_reference.render_reference)


def _grad_inputs(scene, sh):
    return _args(scene, sh) + (BACKGROUND, jnp.zeros((N, 2), jnp.float32))


@pytest.mark.parametrize("name", sorted(GRAD_CASES))
def test_gradients_match_reference_autodiff(scene, name):
    sh = GRAD_CASES[name][2] is not None
    tiled, ref = _loss_fns(name)
    inputs = _grad_inputs(scene, sh)
    (loss_t, out_t), grads_t = tiled(*inputs, cot=_random_cotangent())
    (loss_r, out_r), grads_r = ref(*inputs, cot=_random_cotangent())
    _, _, diag = _reference_fn(GRAD_CASES[name][1], GRAD_CASES[name][2])(*_args(scene, sh))
    assert_image_close(out_t, out_r, diag)
    np.testing.assert_allclose(loss_t, loss_r, rtol=1e-4, atol=1e-6)
    names = ARRAYS + ("backgrounds", "means2d_offset")
    for arg, g_t, g_r in zip(names, grads_t, grads_r, strict=True):
        assert np.all(np.isfinite(g_t)), arg
        assert np.linalg.norm(g_r) > 0, f"reference gradient of {arg} is zero: weak test"
        assert _rel_err(g_t, g_r) < 1e-3, (arg, _rel_err(g_t, g_r))
    # Culled Gaussians (behind camera, near plane, off screen, faint) get no gradient.
    culled = [38, 39, 40, 41, 47]
    for i in range(5):
        np.testing.assert_array_equal(np.asarray(grads_t[i])[culled], 0.0)


def test_gradients_match_finite_differences():
    """Float32 central differences of the tiled renderer on a scene without discontinuities
    (every Gaussian covers every pixel well inside its cut-off; no pixel saturates)."""
    smooth = make_smooth_scene()
    tiled, _ = _loss_fns("classic-RGB+ED")
    inputs = list(_grad_inputs(smooth, sh=False))
    _, _, diag = _reference_fn("classic", None)(*inputs[:7])
    p = diag["proj"]
    assert p.valid.all() and int(diag["count"].min()) == N
    assert float(diag["final_T"].min()) > 1e-2  # far from the 1e-4 stop
    assert float(jnp.diff(jnp.sort(p.depths)).min()) > 0.04  # steps below cannot swap them
    corners = jnp.asarray([[0.5, 0.5], [W - 0.5, 0.5], [0.5, H - 0.5], [W - 0.5, H - 0.5]])
    d = p.means2d[:, None, :] - corners[None]
    a, b, c = (p.conics[:, i, None] for i in range(3))
    sigma = 0.5 * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
    assert bool(jnp.all(sigma < 0.8 * 0.5 * p.extents[:, None] ** 2))  # margin to the cut-off

    cot = _smooth_cotangent()
    _, grads = tiled(*inputs, cot=cot)
    # (argument index, entry, step)
    probes = [
        (0, (3, 0), 2e-2), (0, (17, 2), 2e-2), (1, (5, 1), 2e-2), (2, (9, 2), 2e-2),
        (3, (11,), 1e-2), (4, (20, 1), 5e-2), (5, (0, 3), 1e-2), (5, (2, 3), 1e-2),
        (5, (1, 0), 1e-2), (5, (2, 1), 2e-3), (6, (0, 0), 0.2), (6, (1, 2), 0.2),
        (7, (2,), 5e-2), (8, (4, 0), 0.2), (8, (30, 1), 0.2),
    ]  # fmt: skip
    for arg, idx, h in probes:
        values = []
        for sign in (1.0, -1.0):
            shifted = list(inputs)
            shifted[arg] = inputs[arg].at[idx].add(sign * h)
            (loss, _), _ = tiled(*shifted, cot=cot)
            values.append(float(loss))
        fd = (values[0] - values[1]) / (2 * h)
        g = float(grads[arg][idx])
        # 1% of the value, plus a few float32 roundings of the loss (~0.3) over the step.
        assert abs(fd - g) <= 1e-2 * abs(g) + 2e-7 / h, (arg, idx, fd, g)


def test_means2d_offset_gradient(scene):
    """d loss / d means2d_offset at zero: finite, zero for culled Gaussians, nonzero for most
    visible ones (some are hidden or touch no pixel centre), equal to the reference's gradient
    of its 2D means (and to finite differences: test_gradients_match_finite_differences)."""
    tiled, ref = _loss_fns("classic-RGB+ED")
    inputs = _grad_inputs(scene, sh=False)
    g_t = np.asarray(tiled(*inputs, cot=_random_cotangent())[1][8])
    g_r = np.asarray(ref(*inputs, cot=_random_cotangent())[1][8])
    assert np.all(np.isfinite(g_t))
    _, _, diag = _reference_fn("classic", None)(*_args(scene))
    valid = np.asarray(diag["proj"].valid)
    np.testing.assert_array_equal(g_t[~valid], 0.0)
    assert np.mean(np.abs(g_t[valid]).sum(axis=1) > 0) > 0.75
    assert np.all(np.abs(g_t[[44, 45, 46]]).sum(axis=1) > 0)  # huge and outside-frustum
    assert _rel_err(g_t, g_r) < 1e-3


def test_nonzero_means2d_offset_matches_reference(scene):
    """`means2d_offset` is added to the projected means before binning and compositing, so a
    3 px shift moves Gaussians across tile borders without clipping them."""
    tiled, ref = _loss_fns("classic-RGB+ED")
    inputs = list(_grad_inputs(scene, sh=False))
    inputs[8] = jnp.full((N, 2), 3.0, jnp.float32)
    (_, out_t), _ = tiled(*inputs, cot=_random_cotangent())
    (_, out_r), _ = ref(*inputs, cot=_random_cotangent())
    _, _, diag = _reference_fn("classic", None)(*_args(scene))
    assert_image_close(out_t, out_r, diag)


# ----------------------------------------------------------------------------- capacity


def test_eager_capacity_grows(scene):
    render, alpha, info = gsplat_jax.rasterization(*_args(scene), width=W, height=H, capacity=8)
    assert info["grown"] and not bool(info["overflow"])
    assert info["capacity"] >= int(info["num_intersections"]) > 8
    rgbd, ref_alpha, diag = _reference_fn("classic", None)(*_args(scene))
    assert_image_close(render, expected_image(rgbd, ref_alpha, "RGB", None, diag), diag)


def test_eager_render_reuses_a_larger_compiled_buffer():
    """An eager render needing fewer intersections reuses the buffer compiled for a larger one
    (within EAGER_REUSE_FACTOR) instead of compiling its own size, with the same image."""
    smooth = make_smooth_scene()
    copies = 13  # 624 image-covering Gaussians: ~12,500 intersections with 8 px tiles
    args = [np.tile(np.asarray(smooth[k]), (copies,) + (1,) * (smooth[k].ndim - 1))
            if k not in ("viewmat", "K") else smooth[k] for k in ARRAYS]  # fmt: skip
    kw = dict(width=W, height=H, tile_size=8, render_mode="RGB+ED")  # shapes no other test uses
    _, _, big = gsplat_jax.rasterization(*args, **kw)
    opacities = args[3].copy()
    opacities[: len(opacities) * 2 // 3] = 0.0  # invisible: no tile intersections
    args[3] = opacities
    _, _, probe = gsplat_jax.rasterization(*args, **kw, capacity=big["capacity"])
    needed = int(probe["num_intersections"])
    own = rendering.round_up_capacity(needed, rendering.EAGER_STEPS_PER_OCTAVE)
    assert own < big["capacity"] <= rendering.EAGER_REUSE_FACTOR * needed  # a real reuse
    compiled = rendering._composite._cache_size()
    render, alpha, info = gsplat_jax.rasterization(*args, **kw)
    assert info["capacity"] == big["capacity"] and not info["grown"]
    assert rendering._composite._cache_size() == compiled  # nothing compiled
    want, want_alpha, _ = gsplat_jax.rasterization(*args, **kw, capacity=own)
    np.testing.assert_allclose(render, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(alpha, want_alpha, rtol=1e-6, atol=1e-6)


@functools.cache
def _jitted_render():
    def fn(*args, capacity):
        render, alpha, info = gsplat_jax.rasterization(*args, width=W, height=H, capacity=capacity)
        return (render, alpha), dict(
            overflow=info["overflow"], num_intersections=info["num_intersections"]
        )

    return jax.jit(fn, static_argnames="capacity")


def test_jit_overflow_is_reported_and_retry_fixes_it(scene):
    fn = _jitted_render()
    (render, _), info = fn(*_args(scene), capacity=64)
    assert bool(info["overflow"]) and int(info["num_intersections"]) > 64
    rgbd, ref_alpha, diag = _reference_fn("classic", None)(*_args(scene))
    expected = expected_image(rgbd, ref_alpha, "RGB", None, diag)
    assert np.abs(np.asarray(render) - np.asarray(expected)).max() > 1e-2  # truncated lists

    (render, alpha), info, capacity = rendering.render_with_capacity_retry(fn, 64, *_args(scene))
    assert not bool(info["overflow"]) and capacity >= int(info["num_intersections"])
    assert_image_close(render, expected, diag)
    assert_image_close(alpha, ref_alpha, diag)


# ------------------------------------------------------------------------ pytrees, vmap


def test_tile_sizes_give_the_same_image(scene):
    """Tiles of 8 (`fastest_tile_size` on CPU) and 16 px composite the same Gaussians in the
    same order at every pixel: the same image, bit for bit, surface depth included."""
    assert rendering.fastest_tile_size() == 8  # the tests run on CPU
    kwargs = dict(
        width=W, height=H, sh_degree=3, render_mode="RGB+SD", rasterize_mode="antialiased",
        backgrounds=BACKGROUND,
    )  # fmt: skip
    # Tile 8 is a forward case above (compiled once); 16 with the same settings is not.
    small = gsplat_jax.rasterization(*_args(scene, True), tile_size=8, **kwargs)
    large = gsplat_jax.rasterization(*_args(scene, True), tile_size=16, **kwargs)
    np.testing.assert_array_equal(small[0], large[0])
    np.testing.assert_array_equal(small[1], large[1])


def test_render_pytrees_equals_rasterization(scene):
    alive = np.ones(N, bool)
    alive[[0, 5, 27, 30]] = False  # dead slots, among them two of the opaque stack
    g = gaussians_lib.from_activated(
        scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["sh"], alive
    )
    cam = Camera(K=scene["K"], cam_from_world=scene["viewmat"], width=W, height=H)
    # The configuration of a forward case above (tile 16), so that `direct` is not compiled
    # again; `render` takes tiles of `fastest_tile_size()`, the same image.
    kwargs = dict(render_mode="RGB+D", rasterize_mode="antialiased", backgrounds=BACKGROUND)
    render, alpha, info = gsplat_jax.render(g, cam, **kwargs)
    assert info["tile_size"] == rendering.fastest_tile_size()
    direct = gsplat_jax.rasterization(
        g.means, g.quats, g.scales, g.opacities, g.sh, scene["viewmat"], scene["K"],
        width=W, height=H, sh_degree=3, **kwargs,
    )  # fmt: skip
    np.testing.assert_array_equal(render, direct[0])
    np.testing.assert_array_equal(alpha, direct[1])
    args = list(_args(scene, sh=True))
    args[3] = jnp.where(alive, scene["opacities"], 0.0)
    rgbd, ref_alpha, diag = _reference_fn("antialiased", 3)(*args)
    assert_image_close(render, expected_image(rgbd, ref_alpha, "RGB+D", BACKGROUND, diag), diag)


def test_vmap_over_cameras(scene):
    vm2, _ = _camera(eye=(0.6, -3.8, 0.8))
    viewmats = jnp.stack([scene["viewmat"], jnp.asarray(vm2, jnp.float32)])
    args = _args(scene)

    def one(viewmat):
        render, alpha, info = gsplat_jax.rasterization(
            *args[:5], viewmat, args[6], width=W, height=H, capacity=1024
        )
        return render, alpha, info["overflow"]

    renders, alphas, overflow = jax.vmap(one)(viewmats)
    assert renders.shape == (2, H, W, 3) and not np.asarray(overflow).any()
    for i in range(2):
        cam_args = args[:5] + (viewmats[i], args[6])
        rgbd, ref_alpha, diag = _reference_fn("classic", None)(*cam_args)
        assert_image_close(renders[i], expected_image(rgbd, ref_alpha, "RGB", None, diag), diag)
        assert_image_close(alphas[i], ref_alpha, diag)


# --------------------------------------------------------------------------- edge cases


def test_empty_scene_renders_background():
    viewmat, K = _camera()
    render, alpha, _ = gsplat_jax.rasterization(
        jnp.zeros((0, 3)), jnp.zeros((0, 4)), jnp.zeros((0, 3)), jnp.zeros((0,)),
        jnp.zeros((0, 3)), jnp.asarray(viewmat, jnp.float32), jnp.asarray(K, jnp.float32),
        width=W, height=H, backgrounds=BACKGROUND,
    )  # fmt: skip
    np.testing.assert_array_equal(alpha, 0.0)
    np.testing.assert_allclose(render, jnp.broadcast_to(BACKGROUND, (H, W, 3)))


@pytest.mark.parametrize("mode", ["RGB+MD", "RGB+SD"])
def test_median_depth_has_no_gradient_and_leaves_the_others_unchanged(scene, mode):
    """RGB+MD, RGB+SD: the median channel's cotangent is dropped; the colour and alpha
    gradients are those of RGB+D (whose gradients are checked against the reference above)."""
    cot = _random_cotangent()

    def loss(mode, with_depth):
        def f(means, opacities, colors):
            args = dict(zip(ARRAYS, _args(scene), strict=True))
            args.update(means=means, opacities=opacities, colors=colors)
            render, alpha, _ = gsplat_jax.rasterization(
                *(args[k] for k in ARRAYS), width=W, height=H, render_mode=mode
            )
            channels = 4 if with_depth else 3
            return jnp.sum(cot[..., :channels] * render[..., :channels]) + jnp.sum(
                cot[..., 4:] * alpha
            )

        return jax.grad(f, argnums=(0, 1, 2))(scene["means"], scene["opacities"], scene["colors"])

    with_median = loss(mode, True)
    without = loss("RGB+D", False)
    for a, b in zip(with_median, without, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_unroll_changes_neither_the_image_nor_the_gradients(scene):
    """The tests render with $GSPLAT_JAX_UNROLL=4,2 (tests/conftest.py), which compiles
    faster: the default unroll (16, 8) and none (1, 1) composite the same image and VJP."""
    means, quats, scales, opacities, colors, viewmat, K = _args(scene)
    proj = projection.project(means, quats, scales, opacities, viewmat, K, W, H)
    feats = jnp.concatenate([colors, proj.depths[:, None], jnp.ones((N, 1))], axis=1)
    opac = jnp.where(proj.valid, proj.opacities, 0.0)
    tile = 8
    needed = int(binning.count_intersections(proj.means2d, proj.radii, tile, W, H))
    bins = binning.bin_gaussians(
        proj.means2d, proj.radii, proj.depths, proj.conics, proj.extents, tile_size=tile,
        width=W, height=H, capacity=rendering.round_up_capacity(needed),
    )  # fmt: skip
    cot = _random_cotangent()

    def run(unroll, unroll_backward):
        def loss(means2d, conics, opacities, feats):
            out = rasterize.composite(
                means2d, conics, opacities, proj.extents, feats, bins, width=W, height=H,
                tile_size=tile, unroll=unroll, unroll_backward=unroll_backward,
            )  # fmt: skip
            return jnp.sum(out * cot), out

        fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))
        return fn(proj.means2d, proj.conics, opac, feats)

    assert rasterize.UNROLL == (16, 8)
    (_, image), grads = run(*rasterize.UNROLL)
    (_, plain_image), plain_grads = run(1, 1)
    assert float(jnp.max(image[..., -1])) > 0.9  # opaque pixels: the loops ran long
    np.testing.assert_allclose(image, plain_image, rtol=1e-6, atol=1e-6)
    for g, p in zip(grads, plain_grads, strict=True):
        np.testing.assert_allclose(g, p, rtol=1e-5, atol=1e-6)


def test_unroll_setting_is_read_and_checked(monkeypatch):
    monkeypatch.setenv(rasterize.UNROLL_ENV, "3,5")
    assert rasterize.default_unroll() == (3, 5)
    monkeypatch.delenv(rasterize.UNROLL_ENV)
    assert rasterize.default_unroll() == rasterize.UNROLL
    for bad in ("4", "0,2", "a,b", "1,2,3"):
        monkeypatch.setenv(rasterize.UNROLL_ENV, bad)
        with pytest.raises(ValueError, match=rasterize.UNROLL_ENV):
            rasterize.default_unroll()


def _ray_entry(means, quats, scales, opacities, viewmat, K, u, v):
    """Float64 3D reference: depth [len(u)] where the rays of pixels (u, v) enter the
    ellipsoid m^2 = 2 ln(2 o) of each lone Gaussian (its alpha-0.5 silhouette seen as a
    solid), nan where they miss it. One Gaussian per pixel: arrays [P, ...]."""
    means, quats, scales = (np.asarray(a, np.float64) for a in (means, quats, scales))
    rot = np.asarray(viewmat, np.float64)[:3, :3]
    mu = means @ rot.T + np.asarray(viewmat, np.float64)[:3, 3]
    r = rot @ np.asarray(gsplat_jax.projection.quat_to_rotmat(jnp.asarray(quats)), np.float64)
    inv_cov = r @ (np.eye(3) / scales[:, None, :] ** 2) @ np.swapaxes(r, -1, -2)
    K = np.asarray(K, np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    q = np.einsum("pi,pij,pj->p", d, inv_cov, d)
    b = np.einsum("pi,pij,pj->p", d, inv_cov, mu)
    c = np.einsum("pi,pij,pj->p", mu, inv_cov, mu)
    k2 = 2 * np.log(2 * np.asarray(opacities, np.float64))
    # m(t)^2 = q t^2 - 2 b t + c = k2 at the entry (z-normalised rays: t is the depth).
    disc = b * b - q * (c - k2)
    return np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / q, np.nan)


def test_surface_depth_of_a_lone_gaussian_is_where_its_ray_enters_the_solid():
    """SD of single opaque Gaussians (a ball, flattened and tilted ones, a needle) against the
    exact entry of each pixel's ray into the ellipsoid whose silhouette is the render's
    alpha-0.5 outline (MD reads their centres' depth). The render's depth
    plane is the first-order expansion of the ray's point of highest density about the
    centre's ray, so it misses terms of order z |delta|^2, delta the pixel's offset from the
    projected centre over f (1.6 mm at the outline of a 5 cm ball at 1.5 m, 1.9 mm for the
    needle): within 0.2% of the size plus 3 z |delta|^2 at the pixels within 1 px of the
    centre (which the plane's slope moves by millimetres), 4% over the outline."""
    K = jnp.array([[300.0, 0, 48], [0, 300.0, 48], [0, 0, 1]])
    viewmat = jnp.eye(4)
    cases = [  # scales, rotation (axis-angle about y then x), opacity
        ((0.05, 0.05, 0.05), (0.0, 0.0), 0.99),
        ((0.08, 0.06, 0.01), (0.7, 0.3), 0.9),  # a tilted disc: its plane's slope
        ((0.03, 0.03, 0.09), (0.5, -0.4), 0.95),  # a needle at an angle
        ((0.06, 0.04, 0.03), (-1.1, 0.8), 0.7),
    ]
    for scales, (ay, ax), opacity in cases:
        qy = np.array([np.cos(ay / 2), 0, np.sin(ay / 2), 0])
        qx = np.array([np.cos(ax / 2), np.sin(ax / 2), 0, 0])
        w1, v1, w2, v2 = qy[0], qy[1:], qx[0], qx[1:]
        quat = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
        args = (
            jnp.array([[0.02, -0.01, 1.5]]), jnp.asarray(quat[None], jnp.float32),
            jnp.array([scales], jnp.float32), jnp.array([opacity], jnp.float32),
        )  # fmt: skip
        sd, alpha, info = gsplat_jax.rasterization(
            *args, jnp.zeros((1, 1)), viewmat, K, width=96, height=96, render_mode="SD",
            eps2d=1e-4,
        )  # fmt: skip
        md, _, _ = gsplat_jax.rasterization(
            *args, jnp.zeros((1, 1)), viewmat, K, width=96, height=96, render_mode="MD",
            eps2d=1e-4,
        )  # fmt: skip
        ys, xs = np.nonzero(np.asarray(alpha[..., 0]) > 0.6)  # inside the outline
        u, v = xs + 0.5, ys + 0.5
        rep = [np.repeat(np.asarray(a), len(u), axis=0) for a in args]
        exact = _ray_entry(*rep, viewmat, K, u, v)
        got = np.asarray(sd[..., 0])[ys, xs]
        assert len(u) > 50 and np.all(np.isfinite(exact)), scales
        err = np.abs(got - exact)
        near = np.hypot(*(np.stack([u, v]) - np.asarray(info["means2d"]).T)) <= 1.0
        bound = 0.002 * max(scales) + 3 * 1.5 * (1.0 / 300) ** 2  # 3 z |delta|^2 at 1 px
        assert near.sum() >= 4 and np.all(err[near] <= bound), (scales, err[near].max())
        assert np.all(err <= 0.04 * max(scales)), (scales, err.max())
        np.testing.assert_allclose(np.asarray(md[..., 0])[ys, xs], 1.5)  # the centre's depth
