"""Classic alpha compositing of depth-sorted 2D Gaussians over tiles, with a custom VJP.

The lists come from `gsplat_jax.binning`.

Compositing (gsplat 1.5 "classic"): per pixel, front to back, alpha = min(0.999, o exp(-s))
with s the Mahalanobis term of the pixel centre; contributions with s < 0, beyond the
Gaussian's cut-off extent, or with alpha < 1/255 are skipped; a pixel stops before the
Gaussian that would take its transmittance to 1e-4 or below. Tiles are sorted by list length
and walked `tiles_per_step` at a time, one list entry per tile per step (vectorised over the
group's pixels); a group stops when its lists are exhausted or all its pixels are done.

Median features (`median_channel`): that channel of the output is not the weighted sum but the
feature of the Gaussian at which the pixel's transmittance first falls to 0.5 or below (0 where
it never does): with the depth as feature, the median depth. It is piecewise constant in the
Gaussians' parameters and gets no gradient (its cotangent is dropped).

Surface depth (`surface`, with a median channel holding the centres' depths): the median
feature becomes the depth at which the pixel's ray enters the crossing Gaussian, seen as a
solid of nested ellipsoidal shells: with T the transmittance before it, the shell where its
alpha o exp(-m^2 / 2) equals a_need = 1 - 0.5 / T (the alpha that takes T to 0.5), i.e.
z_c + g . (pixel - mean2d) - sigma_z sqrt(2 ln(o exp(-m^2 / 2) / a_need)), with per-Gaussian
sigma_z (its standard deviation along its centre's ray, in depth units) and g (the depth
gradient across its footprint, a tilted disc's plane; `rendering` computes both). A single
opaque sphere-like Gaussian then reads as the sphere its silhouette shows, not as its centre.

Backward: the same walk front to back recomputes each pixel's transmittance and, from the
saved final colours, the colour still to come behind each Gaussian (gsplat's recurrence
written front to back), so memory stays O(pixels + Gaussians), never O(pixels x Gaussians).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp

from gsplat_jax.binning import TileBins, tile_grid
from gsplat_jax.projection import ALPHA_THRESHOLD

T_MIN = 1e-4  # a pixel stops before its transmittance would reach this
PIXELS_PER_STEP = 16384  # pixels composited together per loop step (measured on CPU)
WALKS = 2  # independent walks over the tile groups: XLA:CPU runs them on separate cores
ALPHA_MAX = 0.999
MEDIAN_T = 0.5  # the median feature is taken where the transmittance falls to this
UNROLL = (16, 8)  # list entries per loop iteration, forward and backward: fastest on CPU
UNROLL_ENV = "GSPLAT_JAX_UNROLL"  # "F,B" overrides UNROLL (the tests compile with 4,2)


def default_unroll() -> tuple[int, int]:
    """(forward, backward) unroll of `composite` when not given: $GSPLAT_JAX_UNROLL as "F,B"
    (read when a render is traced, so set it before the first one) or `UNROLL`.

    The unroll changes neither images nor gradients (tests/test_rendering.py checks 16,8
    against 1,1), only run time against compile time: 16,8 ran fastest on CPU, and 4,2
    compiles a render and its VJP about 30% faster on the 2-core CPU.
    """
    value = os.environ.get(UNROLL_ENV, "")
    if not value:
        return UNROLL
    try:
        forward, backward = (int(v) for v in value.split(","))
    except ValueError:
        forward = backward = 0
    if forward < 1 or backward < 1:
        raise ValueError(f"${UNROLL_ENV}={value!r}: expected two positive integers 'F,B'")
    return forward, backward


@dataclasses.dataclass(frozen=True)
class _Tiling:
    """Static description of the walk over tiles."""

    tile_size: int
    tiles_x: int
    tiles_y: int
    width: int
    height: int
    tiles_per_step: int
    unroll: int
    unroll_backward: int
    median_channel: int  # feature replaced by its value at the median crossing; -1 = none
    surface: bool  # the median channel is the surface depth (needs the surface terms)

    @property
    def num_tiles(self) -> int:
        return self.tiles_x * self.tiles_y


def _pixel_centres(tiles, tiling: _Tiling):
    """Pixel centres [G, P] x, [G, P] y of tiles [G], and [G, P] bool inside the image."""
    ts = tiling.tile_size
    j = jnp.arange(ts * ts, dtype=jnp.int32)
    ix = (tiles[:, None] % tiling.tiles_x) * ts + j % ts
    iy = (tiles[:, None] // tiling.tiles_x) * ts + j // ts
    inside = (ix < tiling.width) & (iy < tiling.height) & (tiles[:, None] < tiling.num_tiles)
    return ix.astype(jnp.float32) + 0.5, iy.astype(jnp.float32) + 0.5, inside


def _tile_groups(bins: TileBins, tiling: _Tiling):
    """Tiles ordered by decreasing list length, in groups [num_groups, G] walked together.

    Grouping tiles of similar length keeps the vectorised walk from idling; padding entries
    use the index num_tiles, an empty tile.
    """
    g = tiling.tiles_per_step
    n_groups = -(-tiling.num_tiles // g)
    order = jnp.argsort(bins.tile_start - bins.tile_end).astype(jnp.int32)
    pad = jnp.full((n_groups * g - tiling.num_tiles,), tiling.num_tiles, jnp.int32)
    return jnp.concatenate([order, pad]).reshape(n_groups, g)


def _tile_range(bins: TileBins, tiles):
    """[G] start, [G] end of tiles [G] (empty for the padding index)."""
    start = jnp.concatenate([bins.tile_start, jnp.zeros((1,), jnp.int32)])[tiles]
    end = jnp.concatenate([bins.tile_end, jnp.zeros((1,), jnp.int32)])[tiles]
    return start, end


def _step_ids(bins: TileBins, start, end, k, sink):
    """Gaussian id [G] at list position k of each tile (`sink`, a transparent row, past the
    end of a list), and [G] bool for k inside the list."""
    slot = start + k
    in_tile = slot < end
    gid = bins.gaussian_ids[jnp.minimum(slot, bins.gaussian_ids.shape[0] - 1)]
    return jnp.where(in_tile, gid, sink), in_tile


def _alpha(p, in_tile, px, py, T, done):
    """One Gaussian per tile against the tile's pixels, gsplat's classic rule.

    Args:
      p: [G, 7] (mx, my, conic a, b, c, opacity, cutoff) of the Gaussian of each tile.
      in_tile: [G]; px, py: [G, P] pixel centres; T: [G, P] transmittance; done: [G, P].

    Returns:
      dict of [G, P] terms: dx, dy, vis (exp(-sigma)), raw (o vis), a (alpha), incl (the pair
      contributes), stop (the pixel stops here); and new T.
    """
    mx, my, ca, cb, cc, opac, cutoff = (p[:, i][:, None] for i in range(7))
    dx = mx - px
    dy = my - py
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    vis = jnp.exp(-sigma)
    raw = opac * vis
    a = jnp.minimum(ALPHA_MAX, raw)
    ok = (sigma >= 0) & (sigma <= cutoff) & (a >= ALPHA_THRESHOLD) & in_tile[:, None] & ~done
    next_T = T * (1.0 - a)
    stop = ok & (next_T <= T_MIN)
    incl = ok & ~stop
    terms = dict(dx=dx, dy=dy, vis=vis, raw=raw, a=a, incl=incl, stop=stop)
    return terms, jnp.where(incl, next_T, T)


def _channel_dot(g, f):
    """sum_d g[..., d] f[:, None, d]: [G, P, D] x [G, D] -> [G, P].

    Written as D fused multiply-adds: XLA:CPU runs this far faster than a dot/einsum with a
    tiny contraction inside the loop body.
    """
    out = g[..., 0] * f[:, None, 0]
    for d in range(1, f.shape[-1]):
        out = out + g[..., d] * f[:, None, d]
    return out


def _loop_cond(start, end):
    """While a tile of the group has list entries left and an open pixel."""

    def cond(carry):
        k, done = carry[0], carry[2]
        return jnp.any((start + k < end) & ~jnp.all(done, axis=-1))

    return cond


def _surface_depth(depth, surf, terms, T):
    """Surface depth [G, P] of the Gaussians [G] at the pixels where they take T to 0.5.

    depth: [G] centre depths; surf: [G, 3] (sigma_z, gx, gy); terms: `_alpha`'s; T: [G, P]
    the transmittance before them.
    """
    a_need = jnp.maximum(1.0 - MEDIAN_T / T, 1e-12)
    shell = jnp.sqrt(2.0 * jnp.maximum(jnp.log(jnp.maximum(terms["raw"], 1e-12) / a_need), 0.0))
    plane = -(surf[:, 1:2] * terms["dx"] + surf[:, 2:3] * terms["dy"])  # dx = mean - pixel
    return depth[:, None] + plane - surf[:, 0:1] * shell


def _forward_group(tiles, params, feats, surf, bins: TileBins, tiling: _Tiling):
    """Composites a group of tiles [G], front to back. -> [G, P, D] accumulated features."""
    px, py, inside = _pixel_centres(tiles, tiling)
    start, end = _tile_range(bins, tiles)
    sink = params.shape[0] - 1

    c = tiling.median_channel

    def body(carry):
        k, T, done, acc, med = carry
        for u in range(tiling.unroll):
            gid, in_tile = _step_ids(bins, start, end, k + u, sink)
            terms, new_T = _alpha(params[gid], in_tile, px, py, T, done)
            w = jnp.where(terms["incl"], terms["a"] * T, 0.0)
            f = feats[gid]
            acc = acc + w[..., None] * f[:, None, :]
            if c >= 0:
                crossed = terms["incl"] & (T > MEDIAN_T) & (new_T <= MEDIAN_T)
                if tiling.surface:
                    value = _surface_depth(f[:, c], surf[gid], terms, T)
                else:
                    value = f[:, None, c]
                med = jnp.where(crossed, value, med)
            T, done = new_T, done | terms["stop"]
        return k + tiling.unroll, T, done, acc, med

    med = jnp.zeros(px.shape) if c >= 0 else None  # None: no carry
    init = (jnp.int32(0), jnp.ones(px.shape), ~inside, jnp.zeros(px.shape + feats.shape[1:]), med)
    _, _, _, acc, med = jax.lax.while_loop(_loop_cond(start, end), body, init)
    return acc if c < 0 else acc.at[..., c].set(med)


def _backward_group(tiles, params, feats, bins, tiling, g, out, grads):
    """Adds a tile group's gradients to grads [N + 1, 7 + D] (row N is the transparent sink).

    g, out: [G, P, D] cotangent and forward output of the group's pixels. With w_j = a_j T_j
    and B_j the colour composited behind j, dL/da_j = T_j (g . f_j) - (g . B_j) / (1 - a_j),
    where g . B_j = g . out - g . (colour up to and including j), carried front to back.
    The sums over a tile's pixels of d_sigma times (dx, dy, dx^2, dx dy, dy^2), and of d_opac,
    come from moments against a basis of tile-local pixel coordinates, the same [P, 6] for
    every tile: one matrix product replaces six reductions a step (12% of the backward on CPU,
    measured on the garden scene at tile 8).
    """
    px, py, inside = _pixel_centres(tiles, tiling)
    start, end = _tile_range(bins, tiles)
    sink = params.shape[0] - 1
    g_total = jnp.sum(g * out, axis=-1)  # [G, P]
    ts = tiling.tile_size
    ox = ((tiles % tiling.tiles_x) * ts).astype(jnp.float32)  # [G] tile origins
    oy = ((tiles // tiling.tiles_x) * ts).astype(jnp.float32)
    j = jnp.arange(ts * ts)
    lu, lv = (j % ts).astype(jnp.float32) + 0.5, (j // ts).astype(jnp.float32) + 0.5
    basis = jnp.stack([jnp.ones_like(lu), lu, lv, lu * lu, lu * lv, lv * lv], axis=-1)  # [P, 6]

    def body(carry):
        k, T, done, g_acc, grads = carry
        for u in range(tiling.unroll_backward):
            gid, in_tile = _step_ids(bins, start, end, k + u, sink)
            p, f = params[gid], feats[gid]
            terms, new_T = _alpha(p, in_tile, px, py, T, done)
            incl, a, raw = terms["incl"], terms["a"], terms["raw"]
            w = jnp.where(incl, a * T, 0.0)
            gf = _channel_dot(g, f)
            g_acc = g_acc + w * gf
            d_alpha = jnp.where(incl, T * gf - (g_total - g_acc) / (1.0 - a), 0.0)
            unclamped = incl & (raw <= ALPHA_MAX)
            d_sigma = jnp.where(unclamped, -raw * d_alpha, 0.0)
            d_opac = jnp.where(unclamped, terms["vis"] * d_alpha, 0.0)
            # Moments of d_sigma (and d_opac) against the basis; with dx = mx - lu, where mx is
            # the mean relative to the tile origin, sum d_sigma dx = mx s0 - su, and so on.
            m = jnp.concatenate([d_sigma, d_opac]) @ basis  # [2G, 6]
            s0, su, sv, suu, suv, svv = (m[: d_sigma.shape[0], i] for i in range(6))
            mx, my = p[:, 0] - ox, p[:, 1] - oy
            sum_x, sum_y = mx * s0 - su, my * s0 - sv
            ca, cb, cc = p[:, 2], p[:, 3], p[:, 4]
            row = jnp.stack(
                [
                    ca * sum_x + cb * sum_y,  # d sigma / d mx = a dx + b dy
                    cb * sum_x + cc * sum_y,
                    0.5 * (mx * mx * s0 - 2.0 * mx * su + suu),
                    mx * my * s0 - mx * sv - my * su + suv,
                    0.5 * (my * my * s0 - 2.0 * my * sv + svv),
                    m[d_sigma.shape[0] :, 0],
                    jnp.zeros(in_tile.shape, jnp.float32),
                ],
                axis=-1,
            )
            d_feat = [jnp.sum(w * g[..., d], axis=1) for d in range(f.shape[-1])]
            row = jnp.concatenate([row, jnp.stack(d_feat, axis=-1)], axis=-1)
            grads = grads.at[gid].add(row)
            T, done = new_T, done | terms["stop"]
        return k + tiling.unroll_backward, T, done, g_acc, grads

    init = (jnp.int32(0), jnp.ones(px.shape), ~inside, jnp.zeros(px.shape), grads)
    return jax.lax.while_loop(_loop_cond(start, end), body, init)[4]


def _to_tiles(image, tiling: _Tiling):
    """[H, W, D] -> [num_tiles + 1, P, D] (zero padded; the last tile is the empty one)."""
    ts = tiling.tile_size
    h, w = tiling.tiles_y * ts, tiling.tiles_x * ts
    image = jnp.pad(image, ((0, h - image.shape[0]), (0, w - image.shape[1]), (0, 0)))
    image = image.reshape(tiling.tiles_y, ts, tiling.tiles_x, ts, -1).transpose(0, 2, 1, 3, 4)
    tiles = image.reshape(tiling.num_tiles, ts * ts, -1)
    return jnp.concatenate([tiles, jnp.zeros_like(tiles[:1])])


def _from_tiles(tiles, tiling: _Tiling):
    """[num_tiles, P, D] -> [H, W, D]."""
    ts = tiling.tile_size
    image = tiles.reshape(tiling.tiles_y, tiling.tiles_x, ts, ts, -1).transpose(0, 2, 1, 3, 4)
    image = image.reshape(tiling.tiles_y * ts, tiling.tiles_x * ts, -1)
    return image[: tiling.height, : tiling.width]


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _composite(params, feats, surf, bins, tiling):
    groups = _tile_groups(bins, tiling)
    # Independent walks over interleaved groups (each gets long and short lists).
    walks = [groups[i::WALKS] for i in range(WALKS)]
    out = jnp.concatenate(
        [
            jax.lax.map(lambda t: _forward_group(t, params, feats, surf, bins, tiling), w)
            for w in walks
        ]
    )
    groups = jnp.concatenate(walks)
    ts2, d = tiling.tile_size**2, feats.shape[1]
    tiles = jnp.zeros((tiling.num_tiles + 1, ts2, d), out.dtype)
    tiles = tiles.at[groups.reshape(-1)].set(out.reshape(-1, ts2, d))
    return _from_tiles(tiles[:-1], tiling)


def _composite_fwd(params, feats, surf, bins, tiling):
    out = _composite(params, feats, surf, bins, tiling)
    return out, (params, feats, surf, bins, out)


def _composite_bwd(tiling, residuals, g):
    params, feats, surf, bins, out = residuals
    if tiling.median_channel >= 0:  # piecewise constant: no gradient
        g = g.at[..., tiling.median_channel].set(0.0)
    groups = _tile_groups(bins, tiling)
    g_tiles, out_tiles = _to_tiles(g, tiling), _to_tiles(out, tiling)
    grads = jnp.zeros((params.shape[0], params.shape[1] + feats.shape[1]), params.dtype)

    def step(grads, tiles):
        grads = _backward_group(
            tiles, params, feats, bins, tiling, g_tiles[tiles], out_tiles[tiles], grads
        )
        return grads, None

    # Independent walks with their own accumulators, summed at the end.
    grads = sum(jax.lax.scan(step, grads, groups[i::WALKS])[0] for i in range(WALKS))
    d_params, d_feats = grads[:, : params.shape[1]], grads[:, params.shape[1] :]
    d_bins = jax.tree.map(lambda x: None, bins)
    d_surf = None if surf is None else jnp.zeros_like(surf)
    return d_params, d_feats, d_surf, d_bins


_composite.defvjp(_composite_fwd, _composite_bwd)


def composite(
    means2d,
    conics,
    opacities,
    extents,
    features,
    bins: TileBins,
    *,
    width: int,
    height: int,
    tile_size: int = 16,
    tiles_per_step: int | None = None,
    unroll: int | None = None,
    unroll_backward: int | None = None,
    median_channel: int | None = None,
    surface: jax.Array | None = None,
) -> jax.Array:
    """Alpha-composites features of depth-sorted 2D Gaussians: sum_i w_i f_i per pixel.

    Differentiable in means2d, conics, opacities and features (custom VJP); `extents` (the
    cut-off in standard deviations) is a constant.

    Args:
      means2d: [N, 2]; conics: [N, 3]; opacities: [N]; extents: [N]; features: [N, D].
      bins: the `TileBins` of these Gaussians for this tiling.
      width, height, tile_size: the image and its tiling.
      tiles_per_step: tiles walked together (vectorised) per step; None = 16384 pixels.
      unroll, unroll_backward: list entries composited per loop iteration in the forward and
        backward passes; None = `default_unroll()`.
      median_channel: a feature index whose output is the median feature instead of the
        weighted sum (see the module docstring; not differentiable), or None.
      surface: optional [N, 3] (sigma_z, gx, gy) per Gaussian: the median channel, which must
        then hold the centres' depths, becomes the surface depth (module docstring).

    Returns:
      [height, width, D] composited features (no background).
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    default_forward, default_backward = default_unroll()
    unroll = default_forward if unroll is None else unroll
    unroll_backward = default_backward if unroll_backward is None else unroll_backward
    if tiles_per_step is None:
        tiles_per_step = max(1, PIXELS_PER_STEP // (tile_size * tile_size))
    c = -1 if median_channel is None else int(median_channel)
    if not -1 <= c < features.shape[1]:
        raise ValueError(
            f"median_channel {median_channel} outside the {features.shape[1]} features"
        )
    if surface is not None and c < 0:
        raise ValueError("surface depth needs median_channel (the centres' depths)")
    tiling = _Tiling(
        tile_size, tiles_x, tiles_y, width, height, tiles_per_step, unroll, unroll_backward, c,
        surface is not None,
    )  # fmt: skip
    cutoff = 0.5 * jax.lax.stop_gradient(extents) ** 2
    params = jnp.concatenate([means2d, conics, opacities[:, None], cutoff[:, None]], axis=1).astype(
        jnp.float32
    )
    # A transparent last row: list padding and empty scenes gather it harmlessly.
    params = jnp.concatenate([params, jnp.zeros((1, params.shape[1]), params.dtype)])
    feats = features.astype(jnp.float32)
    feats = jnp.concatenate([feats, jnp.zeros((1, feats.shape[1]), feats.dtype)])
    surf = None  # None: nothing carried through the VJP when there is no surface depth
    if surface is not None:
        surf = jnp.concatenate([surface.astype(jnp.float32), jnp.zeros((1, 3), jnp.float32)])
    return _composite(params, feats, surf, bins, tiling)
