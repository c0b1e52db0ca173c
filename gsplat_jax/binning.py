"""Tile binning of 2D Gaussians: per tile, the Gaussians that touch it, sorted by depth.

Every Gaussian is listed once per tile that its opacity-aware cut-off ellipse
touches, in depth order. Two levels keep the sort short: (coarse tile, Gaussian) candidates
from each Gaussian's box, at tiles SUBTILES times larger, are tested against the ellipse and
sorted by (tile, depth); each entry is then tested against the fine tiles of its coarse tile
and placed in their lists by prefix sums. Buffers have a static `capacity`, so shapes never
depend on the scene; a buffer that is too small is reported (`TileBins.overflow`), never
silently used: the public `rasterization` re-runs with a larger buffer when it can, and says
so in `info`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

SUBTILES = 4  # fine tiles per coarse tile edge in the two-level binning
# The coarse buffer is capacity // COARSE_SHARE long. An entry of it feeds 1 to SUBTILES^2
# fine entries (5 in the shared garden scene), so a share near that keeps the buffer, whose
# every slot is tested against SUBTILES^2 fine tiles, from being mostly padding.
COARSE_SHARE = 8
_FIRST_NAN_KEY = 0x7F800001  # int32 bit patterns above +inf (NaNs): keys of hidden Gaussians
_NAN_KEYS = 2**31 - 1 - _FIRST_NAN_KEY
_CLAIM_ROUNDS = 8  # rounds of claims among equal depth keys before the pair sort takes over


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TileBins:
    """Gaussian lists per tile, sorted by depth.

    Attributes:
      tile_start, tile_end: [num_tiles] int32 range of each tile in `gaussian_ids`.
      gaussian_ids: [capacity] int32 Gaussian index of each (tile, Gaussian) intersection.
      num_intersections: [] int32 capacity that suffices (`count_intersections`).
      overflow: [] bool, the lists were truncated for want of capacity.
    """

    tile_start: jax.Array
    tile_end: jax.Array
    gaussian_ids: jax.Array
    num_intersections: jax.Array
    overflow: jax.Array


def tile_grid(width: int, height: int, tile_size: int) -> tuple[int, int]:
    """(tiles_x, tiles_y) covering a width x height image."""
    return -(-width // tile_size), -(-height // tile_size)


def tile_ranges(means2d, radii, tile_size, tiles_x, tiles_y):
    """Tile rectangle [x0, x1) x [y0, y1) each Gaussian touches. -> 4 x [N] int32, counts [N]."""
    means2d = jax.lax.stop_gradient(means2d)
    r = radii.astype(means2d.dtype)
    x0 = jnp.clip(jnp.floor((means2d[:, 0] - r[:, 0]) / tile_size), 0, tiles_x).astype(jnp.int32)
    x1 = jnp.clip(jnp.ceil((means2d[:, 0] + r[:, 0]) / tile_size), 0, tiles_x).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor((means2d[:, 1] - r[:, 1]) / tile_size), 0, tiles_y).astype(jnp.int32)
    y1 = jnp.clip(jnp.ceil((means2d[:, 1] + r[:, 1]) / tile_size), 0, tiles_y).astype(jnp.int32)
    visible = jnp.any(radii > 0, axis=-1)
    counts = jnp.where(visible, (x1 - x0) * (y1 - y0), 0)
    return x0, x1, y0, y1, counts


def count_intersections(means2d, radii, tile_size: int, width: int, height: int) -> jax.Array:
    """[] int32 buffer length (`capacity`) that `bin_gaussians` needs for this tiling.

    The larger of the fine candidates (tiles of each Gaussian's box) and COARSE_SHARE times
    the coarse candidates, since the coarse buffer is capacity // COARSE_SHARE long.
    """
    fine = _num_candidates(means2d, radii, tile_size, width, height)
    coarse = _num_candidates(means2d, radii, tile_size * SUBTILES, width, height)
    return jnp.maximum(fine, COARSE_SHARE * coarse)


def _num_candidates(means2d, radii, tile_size, width, height):
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    return jnp.sum(tile_ranges(means2d, radii, tile_size, tiles_x, tiles_y)[-1])


def _ellipse_touches_rect(dx0, dx1, dy0, dy1, conics, extents):
    """Whether the cut-off ellipse d^T Q d <= e^2 meets the rectangle of offsets.

    The rectangle is [dx0, dx1] x [dy0, dy1] in coordinates relative to the Gaussian's
    centre; Q is the conic (a, b, c) [..., 3]; e the extent [...]. Exact for a convex
    quadratic: zero inside, else the minimum over the four edges (each a 1D quadratic).
    """
    a, b, c = conics[..., 0], conics[..., 1], conics[..., 2]

    def q(dx, dy):
        return a * dx * dx + 2.0 * b * dx * dy + c * dy * dy

    def on_vertical(dx):  # edge x = dx, dy in [dy0, dy1]
        return q(dx, jnp.clip(-b * dx / c, dy0, dy1))

    def on_horizontal(dy):  # edge y = dy, dx in [dx0, dx1]
        return q(jnp.clip(-b * dy / a, dx0, dx1), dy)

    inside = (dx0 <= 0) & (dx1 >= 0) & (dy0 <= 0) & (dy1 >= 0)
    edge = jnp.minimum(
        jnp.minimum(on_vertical(dx0), on_vertical(dx1)),
        jnp.minimum(on_horizontal(dy0), on_horizontal(dy1)),
    )
    # A small margin keeps rounding from dropping a tile whose edge pixel contributes.
    return inside | (edge <= extents * extents * (1.0 + 1e-4) + 1e-4)


def _depth_order(depths, counts):
    """Permutation [N] putting Gaussians with intersections in increasing depth order (ties
    by index); the others go last.

    A one-operand sort of 32-bit keys is ~4x faster on CPU than sorting (key, index) pairs:
    the keys are sorted alone, each Gaussian finds its key's first position by binary search,
    and Gaussians sharing a key claim the following positions in index order.
    """
    n = depths.shape[0]
    iota = jnp.arange(n, dtype=jnp.int32)
    bits = jax.lax.bitcast_convert_type(jax.lax.stop_gradient(depths), jnp.int32)
    # Positive floats order like their bit patterns (finite ones lie below 0x7F800000).
    shown = (counts > 0) & (depths > 0) & jnp.isfinite(depths)

    def pair_sort():
        keys = jnp.where(shown, bits, jnp.iinfo(jnp.int32).max)
        return jax.lax.sort((keys, iota), num_keys=1, is_stable=True)[1]

    if n > _NAN_KEYS:  # keys past the finite floats would not be unique
        return pair_sort()
    keys = jnp.where(shown, bits, _FIRST_NAN_KEY + iota)  # the others: unique, after
    slot = jnp.searchsorted(jax.lax.sort(keys), keys, side="left", method="scan")
    slot = slot.astype(jnp.int32)

    def claim(carry):  # the lowest index pending at a slot takes it; the others move on
        rounds, slot, placed = carry
        want = jnp.where(placed, n, slot)
        owner = jnp.full((n + 1,), n, jnp.int32).at[want].min(iota, mode="promise_in_bounds")
        won = placed | (owner[slot] == iota)
        return rounds + 1, jnp.where(won, slot, slot + 1), won

    # A key shared by k Gaussians takes k rounds; past CLAIM_ROUNDS (a plane facing the
    # camera: thousands of equal depths) the pair sort is cheaper.
    _, slot, placed = jax.lax.while_loop(
        lambda c: (c[0] < _CLAIM_ROUNDS) & ~jnp.all(c[2]),
        claim,
        (jnp.int32(0), slot, jnp.zeros((n,), bool)),
    )
    return jax.lax.cond(
        jnp.all(placed),
        lambda: jnp.zeros((n,), jnp.int32).at[slot].set(iota, unique_indices=True),
        pair_sort,
    )


def _tile_rect(tx, ty, tile_size, means):
    """Offsets (dx0, dx1, dy0, dy1) from centres `means` [..., 2] to the pixel centres of tiles
    (tx, ty), which span [t ts + 0.5, (t + 1) ts - 0.5]."""
    return (
        (tx * tile_size).astype(jnp.float32) + 0.5 - means[..., 0],
        ((tx + 1) * tile_size).astype(jnp.float32) - 0.5 - means[..., 0],
        (ty * tile_size).astype(jnp.float32) + 0.5 - means[..., 1],
        ((ty + 1) * tile_size).astype(jnp.float32) - 0.5 - means[..., 1],
    )


def _sorted_candidates(means2d, radii, depths, conics, extents, tile_size, width, height, size):
    """The (tile, Gaussian) pairs whose ellipse touches the tile, sorted by (tile, depth).

    Candidates are the tiles of each Gaussian's box, laid out in depth order in a buffer of
    `size`; those the ellipse misses, and unused slots, get the tile index num_tiles.

    Returns:
      tile [size] int32 sorted, gid [size] int32 Gaussian of each entry, and the number of
      candidates needed (may exceed `size`; the deepest are then dropped).
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    num_tiles = tiles_x * tiles_y
    n = means2d.shape[0]
    x0, x1, y0, y1, counts = tile_ranges(means2d, radii, tile_size, tiles_x, tiles_y)
    order = _depth_order(depths, counts)
    ends = jnp.cumsum(counts[order])
    total = ends[-1]
    slots = jnp.arange(size, dtype=jnp.int32)
    # Depth rank of the Gaussian owning each slot (slots past the total are masked below).
    rank = jnp.repeat(jnp.arange(n, dtype=jnp.int32), counts[order], total_repeat_length=size)
    rank = jnp.minimum(rank, n - 1)
    gid = order[rank]
    # Barriers keep XLA from fusing these slot arrays into their consumers, which on CPU
    # recomputes them (measured: binning 30% slower without).
    rank, gid = jax.lax.optimization_barrier((rank, gid))
    local = slots - (ends[rank] - counts[gid])
    span = jnp.maximum(x1[gid] - x0[gid], 1)
    tx, ty = x0[gid] + local % span, y0[gid] + local // span
    touches = _ellipse_touches_rect(
        *_tile_rect(tx, ty, tile_size, jax.lax.stop_gradient(means2d)[gid]),
        jax.lax.stop_gradient(conics)[gid],
        jax.lax.stop_gradient(extents)[gid],
    )
    used = (slots < total) & touches
    tile = jnp.where(used, ty * tiles_x + tx, num_tiles)
    if (num_tiles + 1) * n <= 2**32:
        # One 32-bit key (tile, depth rank) sorts fastest; ranks are unique within a tile.
        key = tile.astype(jnp.uint32) * jnp.uint32(n) + rank.astype(jnp.uint32)
        key = jax.lax.sort(jax.lax.optimization_barrier(key))
        tile = (key // jnp.uint32(n)).astype(jnp.int32)
        rank = (key % jnp.uint32(n)).astype(jnp.int32)
    else:  # about 3x slower: two keys
        tile, rank = jax.lax.sort((tile, rank), num_keys=2)
    return tile, order[rank], total


def bin_gaussians(
    means2d,
    radii,
    depths,
    conics,
    extents,
    *,
    tile_size: int,
    width: int,
    height: int,
    capacity: int,
) -> TileBins:
    """Lists, per tile, the Gaussians whose cut-off ellipse touches it, sorted by depth.

    Two levels, so that only the short coarse list is sorted: (coarse tile, Gaussian) pairs
    of tiles SUBTILES x larger are sorted by (tile, depth) in a buffer of capacity //
    COARSE_SHARE; each entry is then tested against the SUBTILES^2 fine tiles of its coarse tile,
    and prefix sums of those tests place it in the fine lists, in order (no second sort).

    Args:
      means2d: [N, 2] projected centres; radii: [N, 2] int32 box half-widths (0 = culled);
      depths: [N] sort keys (> 0 for visible Gaussians); conics: [N, 3]; extents: [N].
      tile_size, width, height: tiling of the image; capacity: static buffer length (see
        `count_intersections`).
    """
    tiles_x, tiles_y = tile_grid(width, height, tile_size)
    num_tiles = tiles_x * tiles_y
    n = means2d.shape[0]
    needed = count_intersections(means2d, radii, tile_size, width, height)
    if n == 0:
        empty = jnp.zeros((num_tiles,), jnp.int32)
        ids = jnp.zeros((capacity,), jnp.int32)
        return TileBins(empty, empty, ids, jnp.int32(0), jnp.asarray(False))
    s = SUBTILES
    coarse_size = tile_size * s
    ctx, cty = tile_grid(width, height, coarse_size)
    num_coarse = ctx * cty
    coarse_capacity = max(1, capacity // COARSE_SHARE)
    ctile, cgid, c_needed = _sorted_candidates(
        means2d, radii, depths, conics, extents, coarse_size, width, height, coarse_capacity
    )
    coarse_ids = jnp.arange(num_coarse, dtype=jnp.int32)
    cstart = jnp.searchsorted(ctile, coarse_ids, side="left").astype(jnp.int32)
    cend = jnp.searchsorted(ctile, coarse_ids, side="right").astype(jnp.int32)

    # Each coarse entry against the s x s fine tiles of its coarse tile: mask [Cc, s^2].
    q = jnp.arange(s * s, dtype=jnp.int32)
    valid = ctile < num_coarse
    c = jnp.where(valid, ctile, 0)
    fx = (c % ctx)[:, None] * s + q % s
    fy = (c // ctx)[:, None] * s + q // s
    m = jax.lax.stop_gradient(means2d)[cgid][:, None, :]
    touches = _ellipse_touches_rect(
        *_tile_rect(fx, fy, tile_size, m),
        jax.lax.stop_gradient(conics)[cgid][:, None, :],
        jax.lax.stop_gradient(extents)[cgid][:, None],
    )
    mask = valid[:, None] & (fx < tiles_x) & (fy < tiles_y) & touches
    # cum[i, q]: entries before slot i (of all coarse tiles) that touch subtile q. (On CPU
    # associative_scan runs this ~2.5x faster than jnp.cumsum, measured at 393k x 16.)
    cum = jax.lax.associative_scan(jnp.add, mask.astype(jnp.int32), axis=0)
    cum = jnp.concatenate([jnp.zeros((1, s * s), jnp.int32), cum])
    # Fine tile of each (coarse tile, subtile); each fine tile has exactly one parent.
    gx = (coarse_ids % ctx)[:, None] * s + q % s
    gy = (coarse_ids // ctx)[:, None] * s + q // s
    fine = jnp.where((gx < tiles_x) & (gy < tiles_y), gy * tiles_x + gx, num_tiles)
    counts = cum[cend] - cum[cstart]  # [num_coarse, s^2]
    fine_counts = jnp.zeros((num_tiles + 1,), jnp.int32).at[fine].set(counts)[:num_tiles]
    fine_end = jnp.cumsum(fine_counts)
    fine_start = fine_end - fine_counts
    # Position of each entry in its fine list: list start + entries before it in its tile.
    start_of = jnp.concatenate([fine_start, jnp.zeros((1,), jnp.int32)])[fine[c]]  # [Cc, s^2]
    pos = start_of + cum[:-1] - cum[cstart[c]]
    pos = jnp.where(mask, jnp.minimum(pos, capacity), capacity).reshape(-1)
    src = jnp.broadcast_to(cgid[:, None], mask.shape).reshape(-1)
    # Slot `capacity` takes what does not fit (bounds-checked scatters are slower on CPU).
    ids = jnp.zeros((capacity + 1,), jnp.int32).at[pos].set(src, mode="promise_in_bounds")
    ids = ids[:capacity]
    total = fine_end[-1]
    return TileBins(
        tile_start=jnp.minimum(fine_start, capacity),
        tile_end=jnp.minimum(fine_end, capacity),
        gaussian_ids=ids,
        num_intersections=needed.astype(jnp.int32),
        overflow=(c_needed > coarse_capacity) | (total > capacity),
    )
