"""The public renderer: `rasterization(...)` for one camera (gsplat 1.5 semantics) and
`render(gaussians, camera)` over the package's pytrees.

vmap `rasterization` over cameras for batches. Called outside jit/vmap, the intersection
buffer is sized from the exact count (rounded up to one of 2 sizes per octave, or a larger
size already compiled for the same shapes, so that recompiles are rare); under jit or vmap
the count is not known at trace time, so the given `capacity` is used and `info["overflow"]`
says whether it was too small (then re-run with `capacity >= info["num_intersections"]`;
`render_with_capacity_retry` does this for you).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from gsplat_jax import binning, projection, rasterize, sh
from gsplat_jax.camera import Camera, camera_center
from gsplat_jax.gaussians import Gaussians

RENDER_MODES = ("RGB", "D", "ED", "MD", "SD", "RGB+D", "RGB+ED", "RGB+MD", "RGB+SD")
RASTERIZE_MODES = ("classic", "antialiased")
_STATIC = (
    "width", "height", "sh_degree", "near_plane", "far_plane", "eps2d", "render_mode",
    "rasterize_mode", "tile_size", "tiles_per_step",
)  # fmt: skip


def fastest_tile_size() -> int:
    """The tile edge that renders fastest on JAX's default backend: 8 on CPU, where smaller
    tiles walk shorter lists (`benchmarks/render.py`: the garden scene's forward+backward
    ~1.7x faster than at 16), else 16, gsplat's and `rasterization`'s default. Images are
    the same at either size (each pixel composites the same Gaussians in the same order)."""
    return 8 if jax.default_backend() == "cpu" else 16


def default_capacity(num_gaussians: int) -> int:
    """Intersection buffer used under tracing when none is given: 16 tiles per Gaussian."""
    return max(1 << 12, 16 * num_gaussians)


def round_up_capacity(n: int, steps_per_octave: int = 4) -> int:
    """Smallest capacity >= n on a grid of `steps_per_octave` (a power of 2) sizes per octave
    (few distinct compiled sizes)."""
    n = max(int(n), 1 << 12)
    step = 1 << max(0, (n - 1).bit_length() - steps_per_octave.bit_length())
    return -(-n // step) * step


# Eager calls that size the buffer themselves round up coarsely: a sequence of renders of
# varying content (labelling thousands of views) then compiles a handful of sizes, not dozens.
EAGER_STEPS_PER_OCTAVE = 2
# ... and reuse a larger buffer already compiled for the same shapes when it is at most this
# many times the count: a render's time hardly depends on the buffer (default orchard splat,
# a 600 x 400 photo: 0.090 / 0.100 / 0.107 s with 1.3x / 2.5x / 5x the 103k intersections,
# timed with an ad-hoc script),
# while each new size costs a compile (~4 s on the 2-core CPU).
EAGER_REUSE_FACTOR = 4
_EAGER_CAPACITIES: dict[tuple, set[int]] = {}


def _eager_capacity(shapes_and_static: tuple, needed: int) -> int:
    """The buffer of an eager render needing `needed` entries: the smallest one already
    compiled for the same shapes within EAGER_REUSE_FACTOR x `needed`, else a new rounded size
    (remembered)."""
    used = _EAGER_CAPACITIES.setdefault(shapes_and_static, set())
    fits = [c for c in used if needed <= c <= EAGER_REUSE_FACTOR * max(needed, 1)]
    if fits:
        return min(fits)
    capacity = round_up_capacity(needed, EAGER_STEPS_PER_OCTAVE)
    used.add(capacity)
    return capacity


@functools.partial(jax.jit, static_argnames=_STATIC)
def _prepare(
    means, quats, scales, opacities, colors, viewmat, K, backgrounds, *, width, height,
    sh_degree, near_plane, far_plane, eps2d, render_mode, rasterize_mode, tile_size, tiles_per_step,
):  # fmt: skip
    """Projection, per-Gaussian features [N, D+1] (last = 1 for alpha) and background [D]."""
    del tiles_per_step
    proj = projection.project(
        means, quats, scales, opacities, viewmat, K, width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
        antialiased=rasterize_mode == "antialiased",
    )  # fmt: skip
    if sh_degree is None:
        rgb = colors
    else:
        dirs = means - camera_center(viewmat, xnp=jnp)
        rgb = sh.eval_sh(sh_degree, colors, dirs)
    depth = proj.depths[:, None]
    parts = {
        "RGB": [rgb],
        "D": [depth],
        "ED": [depth],
        "MD": [depth],
        "SD": [depth],
        "RGB+D": [rgb, depth],
        "RGB+ED": [rgb, depth],
        "RGB+MD": [rgb, depth],
        "RGB+SD": [rgb, depth],
    }
    feats = jnp.concatenate(parts[render_mode] + [jnp.ones_like(depth)], axis=1)
    n_color = rgb.shape[1] if render_mode.startswith("RGB") else 0
    bg = jnp.zeros((feats.shape[1] - 1,), feats.dtype)
    if backgrounds is not None and n_color:
        bg = bg.at[:n_color].set(jnp.broadcast_to(backgrounds, (n_color,)))
    surface = None
    if render_mode.endswith("SD"):
        surface = projection.surface_terms(means, quats, scales, viewmat, K)
    needed = binning.count_intersections(proj.means2d, proj.radii, tile_size, width, height)
    return proj, feats, bg, surface, needed


@functools.partial(jax.jit, static_argnames=_STATIC + ("capacity",))
def _composite(
    proj, feats, bg, surface, means2d_offset, *, width, height, sh_degree, near_plane,
    far_plane, eps2d, render_mode, rasterize_mode, tile_size, tiles_per_step, capacity,
):  # fmt: skip
    """Binning and compositing; -> render [H, W, D], alpha [H, W, 1], bins."""
    del sh_degree, near_plane, far_plane, eps2d, rasterize_mode
    means2d = proj.means2d if means2d_offset is None else proj.means2d + means2d_offset
    opac = jnp.where(proj.valid, proj.opacities, 0.0)
    bins = binning.bin_gaussians(
        means2d, proj.radii, proj.depths, proj.conics, proj.extents,
        tile_size=tile_size, width=width, height=height, capacity=capacity,
    )  # fmt: skip
    out = rasterize.composite(
        means2d, proj.conics, opac, proj.extents, feats, bins, width=width, height=height,
        tile_size=tile_size, tiles_per_step=tiles_per_step,
        median_channel=feats.shape[1] - 2 if render_mode[-2:] in ("MD", "SD") else None,
        surface=surface,
    )  # fmt: skip
    alpha = out[..., -1:]
    render = out[..., :-1] + (1.0 - alpha) * bg
    if render_mode in ("ED", "RGB+ED"):
        render = render.at[..., -1:].set(render[..., -1:] / jnp.maximum(alpha, 1e-10))
    return render, alpha, bins


def _concrete_int(x) -> int | None:
    """The value of an integer array, or None if it is only known at run time (traced)."""
    try:
        return int(x)
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError):
        return None


def rasterization(
    means: jax.Array,
    quats: jax.Array,
    scales: jax.Array,
    opacities: jax.Array,
    colors: jax.Array,
    viewmat: jax.Array,
    K: jax.Array,
    *,
    width: int,
    height: int,
    sh_degree: int | None = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    render_mode: str = "RGB",
    rasterize_mode: str = "classic",
    backgrounds: jax.Array | None = None,
    tile_size: int = 16,
    capacity: int | None = None,
    tiles_per_step: int | None = None,
    means2d_offset: jax.Array | None = None,
):
    """Renders Gaussians into one camera (gsplat 1.5 `rasterization` for one camera).

    Args:
      means: [N, 3] world centres; quats: [N, 4] wxyz; scales: [N, 3] std devs;
      opacities: [N] in [0, 1].
      colors: [N, D] features, or [N, K, 3] SH coefficients when `sh_degree` is given.
      viewmat: [4, 4] cam_from_world (OpenCV frame); K: [3, 3] intrinsics.
      width, height: image size in pixels.
      sh_degree: None for plain features, else 0..3.
      near_plane, far_plane, eps2d: as in `projection.project`.
      render_mode: "RGB", "D" (sum w z), "ED" (D / alpha), "MD" (median depth: the depth of
        the Gaussian at which the transmittance falls to 0.5, 0 where alpha stays below 0.5;
        not differentiable), "SD" (surface depth: where the ray enters that Gaussian seen
        as a solid, `gsplat_jax.rasterize`; not differentiable), "RGB+D", "RGB+ED",
        "RGB+MD", "RGB+SD".
      rasterize_mode: "classic" or "antialiased" (opacity compensation for eps2d).
      backgrounds: optional [D] colour added as (1 - alpha) * bg (colour channels only).
      tile_size: tile edge in pixels.
      capacity: length of the (tile, Gaussian) buffer; None = sized automatically.
      tiles_per_step: tiles composited together per step (None: 16384 pixels per step).
      means2d_offset: optional [N, 2] added to the projected means before compositing; the
        gradient of a loss w.r.t. a zero offset is the gradient of the 2D means.

    Returns:
      render [H, W, C], alpha [H, W, 1], info dict with means2d [N, 2], conics [N, 3],
      depths [N], radii [N, 2], opacities [N], visible [N] bool, num_intersections,
      capacity, overflow (bool array), grown (capacity was raised and the pass re-run),
      tile_bins.
    """
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    if rasterize_mode not in RASTERIZE_MODES:
        raise ValueError(f"rasterize_mode must be one of {RASTERIZE_MODES}, got {rasterize_mode!r}")
    if sh_degree is not None and colors.ndim != 3:
        raise ValueError(f"sh_degree={sh_degree} needs colors [N, K, 3], got {colors.shape}")
    static = dict(
        width=width, height=height, sh_degree=sh_degree, near_plane=near_plane,
        far_plane=far_plane, eps2d=eps2d, render_mode=render_mode,
        rasterize_mode=rasterize_mode, tile_size=tile_size, tiles_per_step=tiles_per_step,
    )  # fmt: skip
    proj, feats, bg, surface, needed = _prepare(
        means, quats, scales, opacities, colors, viewmat, K, backgrounds, **static
    )
    known = _concrete_int(needed)
    grown = False
    shapes = (proj.means2d.shape, feats.shape, means2d_offset is None, tuple(static.items()))
    if capacity is None:
        capacity = (
            default_capacity(means.shape[0]) if known is None else _eager_capacity(shapes, known)
        )
    elif known is not None and known > capacity:
        capacity, grown = _eager_capacity(shapes, known), True
    render, alpha, bins = _composite(
        proj, feats, bg, surface, means2d_offset, capacity=capacity, **static
    )
    info = dict(
        means2d=proj.means2d,
        conics=proj.conics,
        depths=proj.depths,
        radii=proj.radii,
        opacities=proj.opacities,
        visible=proj.valid,
        num_intersections=bins.num_intersections,
        capacity=capacity,
        overflow=bins.overflow,
        grown=grown,
        tile_bins=bins,
        width=width,
        height=height,
        tile_size=tile_size,
    )
    return render, alpha, info


def render(gaussians: Gaussians, camera: Camera, **kwargs):
    """`rasterization` of a `Gaussians` pytree (dead slots are invisible) into a `Camera`.

    Uses the SH colours of `gaussians` up to `sh_degree` (default: all it holds), with tiles
    of `fastest_tile_size()` unless `tile_size` is given (the same image at any size).
    """
    kwargs.setdefault("sh_degree", gaussians.sh_degree)
    kwargs.setdefault("tile_size", fastest_tile_size())
    return rasterization(
        gaussians.means,
        gaussians.quats,
        gaussians.scales,
        gaussians.opacities,
        gaussians.sh,
        camera.cam_from_world,
        camera.K,
        width=camera.width,
        height=camera.height,
        **kwargs,
    )


def render_with_capacity_retry(fn, capacity: int, *args, **kwargs):
    """Calls a jitted `fn(*args, capacity=c, **kwargs) -> (out, info)` and re-runs it with a
    larger capacity while `info["overflow"]` is set. Returns (out, info, capacity used)."""
    while True:
        out, info = fn(*args, capacity=capacity, **kwargs)
        if not bool(info["overflow"]):
            return out, info, capacity
        capacity = round_up_capacity(int(info["num_intersections"]))
