"""Tile binning (`gsplat_jax.binning`) against brute force over pixel centres.

A tile's list must hold every Gaussian whose cut-off ellipse d^T Q d <= extent^2 (that is
sigma = d^T Q d / 2 <= extent^2 / 2, the compositor's test) covers one of the tile's pixel
centres, sorted by depth (ties by index), without duplicates or culled Gaussians; the
ellipse-rectangle test is exact up to a small margin, so the lists are hardly longer than
that. Both sorts of the coarse level (one 32-bit key, or (tile, rank) when the key would
overflow) must agree; a too-small buffer is reported and truncates the deepest entries.

Compositing itself is tested against the dense reference in test_rendering.py.
"""

from __future__ import annotations

import functools

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from gsplat_jax import binning, projection
from gsplat_jax.camera import intrinsics, look_at

W, H = 70, 45  # partial edge tiles for 16 and 8 px tiles


@functools.cache
def _bin_fn():
    return jax.jit(
        binning.bin_gaussians, static_argnames=("tile_size", "width", "height", "capacity")
    )


@functools.cache
def _project_fn():
    return jax.jit(projection.project, static_argnums=(6, 7))


# ------------------------------------------------------------------------------- scenes


def random_2d(n=80, seed=0, width=W, height=H):
    """2D Gaussians as the projection makes them: dilated covariances, conics, opacity-aware
    extents, int32 box radii; 15% culled, some boxes off screen, some depths tied."""
    rng = np.random.default_rng(seed)
    means2d = np.stack([rng.uniform(-15, width + 15, n), rng.uniform(-15, height + 15, n)], axis=1)
    theta = rng.uniform(0, np.pi, n)
    s = np.exp(rng.uniform(np.log(0.3), np.log(10.0), (n, 2)))
    cos, sin = np.cos(theta), np.sin(theta)
    xx = cos**2 * s[:, 0] ** 2 + sin**2 * s[:, 1] ** 2 + 0.3
    yy = sin**2 * s[:, 0] ** 2 + cos**2 * s[:, 1] ** 2 + 0.3
    xy = cos * sin * (s[:, 0] ** 2 - s[:, 1] ** 2)
    det = xx * yy - xy**2
    conics = np.stack([yy / det, -xy / det, xx / det], axis=1)
    extents = rng.uniform(0.8, 3.0, n)
    radii = np.ceil(extents[:, None] * np.sqrt(np.stack([xx, yy], axis=1)))
    radii[rng.uniform(size=n) < 0.15] = 0
    depths = rng.uniform(1.0, 10.0, n)
    depths[1::7] = depths[::7][: len(depths[1::7])]  # exact ties: index order decides
    return dict(
        means2d=jnp.asarray(means2d, jnp.float32),
        radii=jnp.asarray(radii, jnp.int32),
        depths=jnp.asarray(depths, jnp.float32),
        conics=jnp.asarray(conics, jnp.float32),
        extents=jnp.asarray(extents, jnp.float32),
    )


def projected_scene(n=80, seed=0, width=W, height=H):
    """A random 3D scene through `projection.project` (with its culling)."""
    rng = np.random.default_rng(seed)
    viewmat = jnp.asarray(look_at((0.3, -4.0, 0.5), (0.0, 0.0, 0.3)))
    K = jnp.asarray(intrinsics(40.0, 42.0, width / 2 + 0.3, height / 2 - 0.6))
    means = rng.normal(0.0, [1.2, 1.0, 0.8], (n, 3))
    means[:3] = [[0.0, -5.0, 0.0], [0.0, -3.999, 0.5], [30.0, 0.0, 0.0]]  # culled
    p = _project_fn()(
        jnp.asarray(means, jnp.float32),
        jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
        jnp.asarray(np.exp(rng.uniform(np.log(0.005), np.log(0.3), (n, 3))), jnp.float32),
        jnp.asarray(rng.uniform(0.002, 1.0, n), jnp.float32),
        viewmat,
        K,
        width,
        height,
    )
    return dict(
        means2d=p.means2d, radii=p.radii, depths=p.depths, conics=p.conics, extents=p.extents
    )


def scene_of(kind, seed=0):
    return (random_2d if kind == "random" else projected_scene)(seed=seed)


def bins_of(scene, tile_size, capacity, width=W, height=H):
    return _bin_fn()(**scene, tile_size=tile_size, width=width, height=height, capacity=capacity)


def tile_lists(bins):
    """The Gaussian ids of each tile, as a list of int arrays."""
    start, end = np.asarray(bins.tile_start), np.asarray(bins.tile_end)
    ids = np.asarray(bins.gaussian_ids)
    return [ids[s:e] for s, e in zip(start, end, strict=True)]


def brute_force_cover(scene, tile_size, width=W, height=H):
    """[N, num_tiles] bool: the Gaussian's cut-off ellipse covers one of the tile's pixel
    centres (all of the tile's, also those of an edge tile beyond the image), in float64."""
    tiles_x, tiles_y = binning.tile_grid(width, height, tile_size)
    m = np.asarray(scene["means2d"], np.float64)
    a, b, c = np.asarray(scene["conics"], np.float64).T
    e2 = np.asarray(scene["extents"], np.float64) ** 2
    ys, xs = np.meshgrid(
        np.arange(tiles_y * tile_size) + 0.5, np.arange(tiles_x * tile_size) + 0.5, indexing="ij"
    )
    dx = xs[None] - m[:, 0, None, None]
    dy = ys[None] - m[:, 1, None, None]
    q = a[:, None, None] * dx**2 + 2 * b[:, None, None] * dx * dy + c[:, None, None] * dy**2
    covered = q <= e2[:, None, None]
    covered &= np.any(np.asarray(scene["radii"]) > 0, axis=1)[:, None, None]
    n = m.shape[0]
    per_tile = covered.reshape(n, tiles_y, tile_size, tiles_x, tile_size).any(axis=(2, 4))
    return per_tile.reshape(n, tiles_x * tiles_y)


# ------------------------------------------------------------------------------ binning


@pytest.mark.parametrize("kind", ["random", "projected"])
@pytest.mark.parametrize("tile_size", [16, 8])
def test_bins_cover_brute_force_sorted_and_tight(kind, tile_size):
    scene = scene_of(kind)
    bins = bins_of(scene, tile_size, capacity=4096)
    needed = binning.count_intersections(scene["means2d"], scene["radii"], tile_size, W, H)
    assert not bool(bins.overflow)
    assert int(bins.num_intersections) == int(needed) <= 4096
    lists = tile_lists(bins)
    tiles_x, tiles_y = binning.tile_grid(W, H, tile_size)
    assert len(lists) == tiles_x * tiles_y

    # The lists are consecutive runs of the buffer, in tile order.
    start, end = np.asarray(bins.tile_start), np.asarray(bins.tile_end)
    assert start[0] == 0 and np.all(start <= end) and np.all(start[1:] == end[:-1])
    assert end[-1] <= int(needed)

    cover = brute_force_cover(scene, tile_size)
    culled = ~np.any(np.asarray(scene["radii"]) > 0, axis=1)
    depths = np.asarray(scene["depths"])
    extra = 0
    for t, ids in enumerate(lists):
        assert len(set(ids.tolist())) == len(ids), f"duplicates in tile {t}"
        assert not culled[ids].any(), f"culled Gaussian in tile {t}"
        expected_order = sorted(ids.tolist(), key=lambda i: (depths[i], i))
        assert ids.tolist() == expected_order, f"tile {t} not sorted by (depth, index)"
        must = set(np.flatnonzero(cover[:, t]).tolist())
        missing = must - set(ids.tolist())
        assert not missing, f"tile {t} misses Gaussians {sorted(missing)}"
        extra += len(ids) - len(must)
    total = int(cover.sum())
    assert total > 3 * tiles_x * tiles_y  # a busy scene, not a vacuous check
    assert extra <= 0.03 * total + 2, (extra, total)


def test_scene_cases_are_present():
    """The binning scenes have culled Gaussians, boxes off screen and tied depths."""
    for kind in ("random", "projected"):
        visible = np.any(np.asarray(scene_of(kind)["radii"]) > 0, axis=1)
        assert 5 <= (~visible).sum() <= 40, kind
    scene = random_2d()
    counts = np.asarray(binning.tile_ranges(scene["means2d"], scene["radii"], 16, 5, 3)[-1])
    visible = np.any(np.asarray(scene["radii"]) > 0, axis=1)
    assert ((counts == 0) & visible).sum() >= 1  # a box entirely off screen
    depths = np.asarray(scene["depths"])
    assert len(np.unique(depths[visible])) < visible.sum()


def test_tile_ranges_against_boxes():
    scene = random_2d()
    ranges = binning.tile_ranges(scene["means2d"], scene["radii"], 16, 5, 3)
    x0, x1, y0, y1, counts = (np.asarray(v) for v in ranges)
    m, r = np.asarray(scene["means2d"], np.float64), np.asarray(scene["radii"])

    def meets(lo, hi, num):  # tiles whose [16 t, 16 (t + 1)) meets the open interval (lo, hi)
        return [t for t in range(num) if 16 * t < hi and 16 * (t + 1) > lo]

    for i in range(m.shape[0]):
        tx = meets(m[i, 0] - r[i, 0], m[i, 0] + r[i, 0], 5)
        ty = meets(m[i, 1] - r[i, 1], m[i, 1] + r[i, 1], 3)
        visible = (r[i] > 0).any()
        assert counts[i] == (len(tx) * len(ty) if visible else 0), i
        if visible and tx and ty:
            assert (x0[i], x1[i], y0[i], y1[i]) == (tx[0], tx[-1] + 1, ty[0], ty[-1] + 1), i


# ----------------------------------------------------------- the ellipse-rectangle test


def _random_rects(n, seed):
    """Conics, extents and rectangles of offsets, some containing the centre, some
    degenerate (a segment or a point), most near the ellipse."""
    rng = np.random.default_rng(seed)
    s = np.exp(rng.uniform(np.log(0.5), np.log(8.0), (n, 2)))
    theta = rng.uniform(0, np.pi, n)
    cos, sin = np.cos(theta), np.sin(theta)
    xx = cos**2 * s[:, 0] ** 2 + sin**2 * s[:, 1] ** 2
    yy = sin**2 * s[:, 0] ** 2 + cos**2 * s[:, 1] ** 2
    xy = cos * sin * (s[:, 0] ** 2 - s[:, 1] ** 2)
    det = xx * yy - xy**2
    conics = np.stack([yy / det, -xy / det, xx / det], axis=1)
    extents = rng.uniform(0.5, 3.0, n)
    reach = 1.5 * extents[:, None] * np.sqrt(np.stack([xx, yy], axis=1))
    lo = rng.uniform(-reach, reach)
    size = rng.uniform(0, 0.8 * reach) * (rng.uniform(size=(n, 2)) > 0.1)
    rect = np.stack([lo[:, 0], lo[:, 0] + size[:, 0], lo[:, 1], lo[:, 1] + size[:, 1]], axis=1)
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)  # noqa: E731
    return f32(conics), f32(extents), f32(rect)


def _exact_min(conics, rects):
    """[n] min of d^T Q d over each rectangle (float64), by enumerating the KKT cases of a
    convex quadratic on a box: the free minimum (the centre) if inside, else the 1D minimum on
    an edge's line if it lies on the edge, else a corner."""
    a, b, c = conics.T
    x0, x1, y0, y1 = rects.T

    def q(dx, dy):
        return a * dx**2 + 2 * b * dx * dy + c * dy**2

    inside = (x0 <= 0) & (x1 >= 0) & (y0 <= 0) & (y1 >= 0)
    cands = [np.where(inside, 0.0, np.inf)]
    cands += [q(x, y) for x in (x0, x1) for y in (y0, y1)]
    for x in (x0, x1):
        y = -b * x / c
        cands.append(np.where((y0 <= y) & (y <= y1), q(x, y), np.inf))
    for y in (y0, y1):
        x = -b * y / a
        cands.append(np.where((x0 <= x) & (x <= x1), q(x, y), np.inf))
    return np.min(cands, axis=0)


def _solver_min(conic, rect):
    """The same minimum by a bounded quasi-Newton solve (checks `_exact_min`)."""
    a, b, c = conic
    hess = 2 * np.array([[a, b], [b, c]])
    res = minimize(
        lambda d: 0.5 * d @ hess @ d,
        x0=np.array([(rect[0] + rect[1]) / 2, (rect[2] + rect[3]) / 2]),
        jac=lambda d: hess @ d,
        bounds=[(rect[0], rect[1]), (rect[2], rect[3])],
        method="L-BFGS-B",
        options=dict(ftol=1e-15, gtol=1e-12),
    )
    return res.fun


@jax.jit
def _touches_jit(conics, extents, rects):
    return binning._ellipse_touches_rect(
        rects[:, 0], rects[:, 1], rects[:, 2], rects[:, 3], conics, extents
    )


def _touches(conics, extents, rects, size=256):
    """_ellipse_touches_rect on float32 inputs, padded to one shape (compiled once)."""
    n = len(extents)
    assert n <= size
    pad = lambda x: np.concatenate([x, np.ones((size - n,) + x.shape[1:])])  # noqa: E731
    args = (pad(conics), pad(np.asarray(extents)), pad(rects))
    return np.asarray(_touches_jit(*(jnp.asarray(x, jnp.float32) for x in args)))[:n]


def test_ellipse_touches_rect_against_fine_grid_and_exact_minimum():
    conics, extents, rects = _random_rects(250, seed=5)
    got = _touches(conics, extents, rects)
    g = np.linspace(0.0, 1.0, 41)
    exact = _exact_min(conics, rects)
    solver = [_solver_min(c, r) for c, r in zip(conics[:40], rects[:40], strict=True)]
    np.testing.assert_allclose(exact[:40], solver, rtol=1e-7, atol=1e-9)
    e2 = extents**2
    for i in range(len(got)):
        x0, x1, y0, y1 = rects[i]
        dx, dy = np.meshgrid(x0 + g * (x1 - x0), y0 + g * (y1 - y0))
        a, b, c = conics[i]
        grid_q = a * dx**2 + 2 * b * dx * dy + c * dy**2
        assert grid_q.min() >= exact[i] * (1 - 1e-6) - 1e-9  # the reference minimum is right
        if (grid_q <= e2[i]).any():
            assert got[i], f"false negative {i}: grid hit, exact min {exact[i]} <= {e2[i]}"
        if exact[i] <= e2[i]:
            assert got[i], f"false negative {i}: exact min {exact[i]} <= {e2[i]}"
        if got[i] and exact[i] > e2[i]:  # false positives only within the margin
            assert exact[i] <= e2[i] * (1 + 1e-4) * (1 + 1e-5) + 1e-4, (i, exact[i], e2[i])
    assert 0.2 < got.mean() < 0.8  # both outcomes are well represented


def test_ellipse_touches_rect_is_exact_at_the_boundary():
    """Extents set 0.1% either side of the exact minimum: the test flips with them."""
    conics, _, rects = _random_rects(250, seed=6)
    exact = _exact_min(conics, rects)
    keep = exact > 0.5  # rectangles that miss the centre by a fair distance
    assert keep.sum() > 100
    conics, rects, exact = conics[keep], rects[keep], exact[keep]
    assert _touches(conics, np.sqrt(exact) * 1.001, rects).all()
    assert not _touches(conics, np.sqrt(exact) * 0.999, rects).any()


def test_rectangle_containing_the_centre_always_touches():
    conics, _, _ = _random_rects(20, seed=7)
    rects = np.tile([-1.0, 2.0, -3.0, 0.5], (20, 1))
    assert _touches(conics, np.full(20, 1e-3), rects).all()
    assert _touches(conics, np.full(20, 1e-3), np.zeros((20, 4))).all()  # the centre itself


# --------------------------------------------------------------------- the two sorts


def _sort_operand_counts(fn, *args):
    """(operands, num_keys) of every sort in the jaxpr of fn(*args)."""
    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    sorts = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "sort":
                sorts.append((len(eqn.invars), eqn.params["num_keys"]))
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr)
    return sorts


SORT_N, SORT_VISIBLE, SORT_WIDTH = 2**16, 300, 4096
# The sort runs on coarse tiles (16 * SUBTILES = 64 px): 64 coarse columns, and 1023 rows keep
# (num_coarse_tiles + 1) N within 2^32 while 1024 rows exceed it.
COARSE = 16 * binning.SUBTILES
SORT_HEIGHTS = {"32-bit key": 1023 * COARSE, "fallback": 1024 * COARSE}


@functools.cache
def _sort_scene():
    """N = 2^16 Gaussians, 300 of them visible (at random indices, some depths tied), all in
    the top tile rows, so that both tilings of SORT_HEIGHTS must give the same lists."""
    rng = np.random.default_rng(8)
    small = random_2d(SORT_VISIBLE, seed=8, width=1500, height=1200)
    idx = np.sort(rng.choice(SORT_N, SORT_VISIBLE, replace=False))
    scene = {}
    for k, v in small.items():
        full = np.zeros((SORT_N,) + v.shape[1:], v.dtype)
        if k == "conics":
            full[:] = [1.0, 0.0, 1.0]
        if k == "depths":
            full[:] = rng.uniform(1.0, 10.0, SORT_N)  # culled ones have depths too
        full[idx] = np.asarray(v)
        if k == "depths":
            full[idx[:20]] = full[idx[20]]  # ties
        scene[k] = jnp.asarray(full)
    return scene, idx


def _sort_bins(name):
    """TileBins of the sort scene for one tiling, after checking which sort it traces."""
    scene, _ = _sort_scene()
    height = SORT_HEIGHTS[name]
    tiles = (SORT_WIDTH // COARSE) * (height // COARSE)
    assert ((tiles + 1) * SORT_N <= 2**32) == (name == "32-bit key")
    fn = functools.partial(
        binning.bin_gaussians, tile_size=16, width=SORT_WIDTH, height=height, capacity=8192
    )
    sorts = _sort_operand_counts(fn, *scene.values())
    assert ((2, 2) in sorts) == (name == "fallback"), sorts
    return bins_of(scene, 16, 8192, width=SORT_WIDTH, height=height)


def test_32bit_key_sort_on_a_large_scene():
    """The 32-bit key branch near its limit: (num_tiles + 1) N just within 2^32."""
    scene, idx = _sort_scene()
    bins = _sort_bins("32-bit key")
    assert not bool(bins.overflow) and int(bins.num_intersections) > SORT_VISIBLE
    depths = np.asarray(scene["depths"])
    lists = [ids for ids in tile_lists(bins) if len(ids)]
    for ids in lists:
        assert ids.tolist() == sorted(ids.tolist(), key=lambda i: (depths[i], i))
        assert len(set(ids.tolist())) == len(ids)
    assert np.isin(np.concatenate(lists), idx).all()
    assert sum(len(ids) for ids in lists) > SORT_VISIBLE


def test_32bit_key_and_fallback_sorts_agree():
    """Both sorts give the same TileBins (the fallback's extra tile row is empty)."""
    slow = _sort_bins("fallback")
    fast = _sort_bins("32-bit key")
    num_fast = fast.tile_start.shape[0]
    np.testing.assert_array_equal(fast.num_intersections, slow.num_intersections)
    np.testing.assert_array_equal(fast.overflow, slow.overflow)
    np.testing.assert_array_equal(fast.gaussian_ids, slow.gaussian_ids)
    np.testing.assert_array_equal(fast.tile_start, slow.tile_start[:num_fast])
    np.testing.assert_array_equal(fast.tile_end, slow.tile_end[:num_fast])
    np.testing.assert_array_equal(slow.tile_start[num_fast:], fast.tile_end[-1])
    np.testing.assert_array_equal(slow.tile_end[num_fast:], fast.tile_end[-1])


# ---------------------------------------------------------------- capacity, edge cases


def test_overflow_is_reported_and_truncates_the_deepest():
    scene = random_2d()

    def candidates(tile_size):
        tiles_x, tiles_y = binning.tile_grid(W, H, tile_size)
        ranges = binning.tile_ranges(scene["means2d"], scene["radii"], tile_size, tiles_x, tiles_y)
        return int(np.asarray(ranges[-1]).sum())

    needed = int(binning.count_intersections(scene["means2d"], scene["radii"], 16, W, H))
    s = binning.SUBTILES
    assert needed == max(candidates(16), binning.COARSE_SHARE * candidates(16 * s))
    capacity = needed // 2
    full = bins_of(scene, 16, capacity=4096)
    cut = bins_of(scene, 16, capacity=capacity)
    assert bool(cut.overflow) and int(cut.num_intersections) == needed > capacity
    assert cut.gaussian_ids.shape == (capacity,)
    assert int(cut.tile_end.max()) <= capacity
    # Candidates are laid out in depth order, so each tile keeps a prefix of its list.
    kept = 0
    for a, b in zip(tile_lists(full), tile_lists(cut), strict=True):
        np.testing.assert_array_equal(b, a[: len(b)])
        kept += len(b)
    assert 0 < kept < sum(len(a) for a in tile_lists(full))

    # Exactly the capacity count_intersections asks for is enough.
    exact = bins_of(scene, 16, capacity=needed)
    assert not bool(exact.overflow) and int(exact.num_intersections) == needed
    for a, b in zip(tile_lists(full), tile_lists(exact), strict=True):
        np.testing.assert_array_equal(a, b)


def test_empty_and_all_culled_inputs_give_empty_lists():
    tiles_x, tiles_y = binning.tile_grid(W, H, 16)
    empty = {k: v[:0] for k, v in random_2d().items()}
    bins = binning.bin_gaussians(**empty, tile_size=16, width=W, height=H, capacity=32)
    culled = random_2d()
    culled["radii"] = jnp.zeros_like(culled["radii"])
    bins_culled = bins_of(culled, 16, capacity=4096)  # the shapes of the first test
    for b in (bins, bins_culled):
        assert b.tile_start.shape == b.tile_end.shape == (tiles_x * tiles_y,)
        np.testing.assert_array_equal(b.tile_start, b.tile_end)
        assert int(b.num_intersections) == 0 and not bool(b.overflow)
    assert bins.gaussian_ids.shape == (32,)
    assert int(binning.count_intersections(empty["means2d"], empty["radii"], 16, W, H)) == 0


def test_depth_order_puts_visible_first_by_depth():
    depths = np.array([3.0, 1.0, 2.0, 1.0, 0.5, -1.0, 2.0, 0.0, 7.0, 1e-30], np.float32)
    counts = np.array([1, 4, 0, 2, 3, 5, 1, 1, 1, 2], np.int32)
    order = np.asarray(binning._depth_order(jnp.asarray(depths), jnp.asarray(counts)))
    visible = (counts > 0) & (depths > 0)
    expected_first = sorted(np.flatnonzero(visible), key=lambda i: (depths[i], i))
    expected = expected_first + np.flatnonzero(~visible).tolist()
    assert order.tolist() == expected
    assert order.tolist()[:6] == [9, 4, 1, 3, 6, 0]


@pytest.mark.parametrize(
    "patch",
    [
        {"_CLAIM_ROUNDS": 1000},  # every tie claimed in rounds (groups of ~48)
        {"_CLAIM_ROUNDS": 2},  # too many ties: the pair sort behind lax.cond
        {"_NAN_KEYS": 10},  # past 2^23 Gaussians: the pair sort alone
    ],
)
def test_depth_order_breaks_many_ties_by_index(monkeypatch, patch):
    """Groups of equal depths take their positions in index order on each of the three paths."""
    for name, value in patch.items():
        monkeypatch.setattr(binning, name, value)
    rng = np.random.default_rng(3)
    depths = rng.choice(np.float32([0.5, 1.0, 1.0 + 2**-20, 4.0, -2.0]), 240).astype(np.float32)
    counts = rng.integers(0, 3, 240).astype(np.int32)
    order = np.asarray(binning._depth_order(jnp.asarray(depths), jnp.asarray(counts)))
    visible = (counts > 0) & (depths > 0)
    first = np.lexsort((np.arange(240), depths))  # by depth, then index
    expected_first = first[visible[first]]
    np.testing.assert_array_equal(order[: visible.sum()], expected_first)
    np.testing.assert_array_equal(np.sort(order[visible.sum() :]), np.flatnonzero(~visible))
