"""A slow, obviously-right renderer that the tiled one is tested against.

No tiles, no batches, no custom VJP: every pixel composites every valid Gaussian, one at a
time in depth order (a `lax.scan`, vectorised over pixels), so that plain JAX autodiff of it
gives ground-truth gradients. Projection is `gsplat_jax.projection.project` (tested on its
own in test_projection.py). A float64 NumPy per-pixel loop (`composite_numpy`) checks the
scan itself on tiny scenes.

Compositing (gsplat 1.5 "classic"), per pixel centre (x + 0.5, y + 0.5), front to back:
  d = mean2d - pixel; sigma = 0.5 (a dx^2 + c dy^2) + b dx dy; alpha = min(0.999, o exp(-sigma));
  skip if sigma < 0, sigma > extent^2 / 2, or alpha < 1/255;
  if T (1 - alpha) <= 1e-4 the pixel stops (this Gaussian and all later ones are excluded);
  else w = alpha T and T <- T (1 - alpha).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gsplat_jax import projection, sh
from gsplat_jax.camera import camera_center

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4


def pixel_centres(width: int, height: int):
    """[H * W] x and y of the pixel centres, row-major."""
    ys, xs = jnp.meshgrid(jnp.arange(height) + 0.5, jnp.arange(width) + 0.5, indexing="ij")
    return xs.reshape(-1), ys.reshape(-1)


def composite_dense(
    means2d, conics, opacities, extents, valid, depths, features, width, height, surface=None
):
    """Composites every valid Gaussian into every pixel, sequentially in depth order.

    Args:
      means2d: [N, 2]; conics: [N, 3] (a, b, c); opacities: [N]; extents: [N] cut-off in
        standard deviations; valid: [N] bool; depths: [N] sort keys; features: [N, D].
      width, height: image size.
      surface: optional [N, 3] (sigma_z, gx, gy) of `projection.surface_terms`.

    Returns:
      features [H, W, D], alpha [H, W, 1] (= sum of weights), and a dict of diagnostics:
      stopped [H, W] bool (the pixel hit the 1e-4 stop), count [H, W] Gaussians composited,
      final_T [H, W], median [H, W] the depth of the Gaussian at which T fell to 0.5 or below
      (0 where it never did), surface [H, W] (with `surface`) that Gaussian's surface depth:
      its centre depth + g . (pixel - mean2d) - sigma_z sqrt(2 ln(o exp(-sigma) / a_need)),
      a_need = 1 - 0.5 / T the alpha that takes T to 0.5 (0 where T never falls to 0.5).
    """
    if surface is None:
        surface = jnp.zeros((depths.shape[0], 3))
    px, py = pixel_centres(width, height)
    order = jnp.argsort(jax.lax.stop_gradient(depths), stable=True)

    def safe(x, fill):
        """Invalid Gaussians never contribute; harmless values keep NaN/inf out of autodiff."""
        return jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, fill)

    xs = (
        safe(means2d, 0.0)[order],
        safe(conics, 1.0)[order],
        safe(opacities, 0.0)[order],
        0.5 * jax.lax.stop_gradient(extents)[order] ** 2,
        valid[order],
        safe(features, 0.0)[order],
        jax.lax.stop_gradient(depths)[order],
        safe(surface, 0.0)[order],
    )

    def step(carry, x):
        T, done, acc, wsum, count, median, surf_depth = carry
        m, (ca, cb, cc), o, cutoff, ok, f, z, (sz, gx, gy) = x
        dx = m[0] - px
        dy = m[1] - py
        sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        alpha = jnp.minimum(ALPHA_MAX, o * jnp.exp(-jnp.maximum(sigma, 0.0)))
        contrib = ok & ~done & (sigma >= 0) & (sigma <= cutoff) & (alpha >= ALPHA_MIN)
        next_T = T * (1.0 - alpha)
        stop = contrib & (next_T <= T_MIN)
        use = contrib & ~stop
        w = jnp.where(use, alpha * T, 0.0)
        crossed = use & (T > 0.5) & (next_T <= 0.5)
        a_need = jnp.maximum(1.0 - 0.5 / T, 1e-12)
        raw = o * jnp.exp(-jnp.maximum(sigma, 0.0))
        shell = jnp.sqrt(2.0 * jnp.maximum(jnp.log(jnp.maximum(raw, 1e-12) / a_need), 0.0))
        here = z - (gx * dx + gy * dy) - sz * shell
        carry = (
            jnp.where(use, next_T, T),
            done | stop,
            acc + w[:, None] * f[None, :],
            wsum + w,
            count + use.astype(jnp.int32),
            jnp.where(crossed, z, median),
            jnp.where(crossed, here, surf_depth),
        )
        return carry, None

    n_pix = px.shape[0]
    init = (
        jnp.ones(n_pix),
        jnp.zeros(n_pix, bool),
        jnp.zeros((n_pix, features.shape[1])),
        jnp.zeros(n_pix),
        jnp.zeros(n_pix, jnp.int32),
        jnp.zeros(n_pix),
        jnp.zeros(n_pix),
    )
    (T, done, acc, wsum, count, median, surf_depth), _ = jax.lax.scan(step, init, xs)
    diag = dict(
        stopped=done.reshape(height, width),
        count=count.reshape(height, width),
        final_T=T.reshape(height, width),
        median=median.reshape(height, width),
        surface=surf_depth.reshape(height, width),
    )
    return acc.reshape(height, width, -1), wsum.reshape(height, width, 1), diag


def render_reference(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmat,
    K,
    *,
    width,
    height,
    sh_degree=None,
    near_plane=0.01,
    far_plane=1e10,
    eps2d=0.3,
    render_mode="RGB",
    rasterize_mode="classic",
    backgrounds=None,
    means2d_offset=None,
):
    """Same arguments and outputs as `gsplat_jax.rasterization` for one camera.

    Returns render [H, W, C], alpha [H, W, 1], and a dict with the `Projected` ("proj") and
    the compositing diagnostics of `composite_dense`.
    """
    proj = projection.project(
        means, quats, scales, opacities, viewmat, K, width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
        antialiased=rasterize_mode == "antialiased",
    )  # fmt: skip
    if sh_degree is None:
        rgb = colors
    else:
        rgb = sh.eval_sh(sh_degree, colors, means - camera_center(viewmat, xnp=jnp))
    depth = proj.depths[:, None]
    if render_mode == "RGB":
        feats = rgb
    elif render_mode in ("D", "ED", "MD", "SD"):
        feats = depth
    elif render_mode in ("RGB+D", "RGB+ED", "RGB+MD", "RGB+SD"):
        feats = jnp.concatenate([rgb, depth], axis=1)
    else:
        raise ValueError(render_mode)
    means2d = proj.means2d if means2d_offset is None else proj.means2d + means2d_offset
    surface = projection.surface_terms(means, quats, scales, viewmat, K)
    out, alpha, diag = composite_dense(
        means2d, proj.conics, proj.opacities, proj.extents, proj.valid, proj.depths, feats,
        width, height, surface,
    )  # fmt: skip
    n_color = rgb.shape[1] if render_mode.startswith("RGB") else 0
    if render_mode.endswith("ED"):
        out = out.at[..., -1:].set(out[..., -1:] / jnp.maximum(alpha, 1e-10))
    if render_mode.endswith("MD"):
        out = out.at[..., -1].set(diag["median"])
    if render_mode.endswith("SD"):
        out = out.at[..., -1].set(diag["surface"])
    if backgrounds is not None and n_color:
        bg = jnp.concatenate(
            [jnp.broadcast_to(backgrounds, (n_color,)), jnp.zeros(out.shape[-1] - n_color)]
        )
        out = out + (1.0 - alpha) * bg
    diag["proj"] = proj
    return out, alpha, diag


def composite_numpy(means2d, conics, opacities, extents, valid, depths, features, width, height):
    """The same compositing as `composite_dense`, as a float64 per-pixel Python loop.

    For tiny scenes only (it checks `composite_dense`). Returns features [H, W, D], alpha
    [H, W, 1].
    """
    means2d, conics, opacities, extents, depths, features = (
        np.asarray(x, np.float64) for x in (means2d, conics, opacities, extents, depths, features)
    )
    valid = np.asarray(valid, bool)
    order = np.argsort(depths, kind="stable")
    out = np.zeros((height, width, features.shape[1]))
    alpha_img = np.zeros((height, width, 1))
    for y in range(height):
        for x in range(width):
            T = 1.0
            for i in order:
                if not valid[i]:
                    continue
                dx = means2d[i, 0] - (x + 0.5)
                dy = means2d[i, 1] - (y + 0.5)
                a, b, c = conics[i]
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                if sigma < 0 or sigma > 0.5 * extents[i] ** 2:
                    continue
                alpha = min(ALPHA_MAX, opacities[i] * np.exp(-sigma))
                if alpha < ALPHA_MIN:
                    continue
                if T * (1.0 - alpha) <= T_MIN:
                    break
                out[y, x] += alpha * T * features[i]
                alpha_img[y, x, 0] += alpha * T
                T *= 1.0 - alpha
    return out, alpha_img
