"""Tests of MCMC densification (gsplat_jax.strategy.mcmc)."""

import dataclasses
import math
from decimal import Decimal, getcontext

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gsplat_jax import gaussians as gaussians_lib
from gsplat_jax.strategy import mcmc

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "sh")


def _eq9_reference(o: float, n: int) -> tuple[float, float]:
    """Eq. 9 as written (double binomial sum), in 50-digit decimal arithmetic."""
    getcontext().prec = 50
    one, o = Decimal(1), Decimal(o)
    p = one - (one - o) ** (one / Decimal(n))
    denom = sum(
        Decimal(math.comb(i - 1, k)) * (-1) ** k * p ** (k + 1) / Decimal(k + 1).sqrt()
        for i in range(1, n + 1)
        for k in range(i)
    )
    return float(p), float(o / denom)


def _make(capacity, num_alive, seed=0, opacity=None, sh_bases=4):
    """Random Gaussians: `num_alive` live slots first, the rest not alive."""
    rng = np.random.default_rng(seed)
    opac = rng.uniform(0.05, 0.95, capacity) if opacity is None else np.broadcast_to(
        opacity, (capacity,)
    )  # fmt: skip
    return gaussians_lib.from_activated(
        means=rng.normal(size=(capacity, 3)),
        quats=rng.normal(size=(capacity, 4)),
        scales=rng.uniform(0.01, 0.1, (capacity, 3)),
        opacities=opac,
        sh=rng.normal(size=(capacity, sh_bases, 3)) * 0.3,
        alive=np.arange(capacity) < num_alive,
    )


def _params(g):
    return {k: getattr(g, k) for k in PARAMS}


def _adam_state(g, seed=1):
    """An optax Adam state with non-zero moments (and its scalar step count)."""
    state = optax.adam(1e-3).init(_params(g))
    keys = iter(jax.random.split(jax.random.key(seed), 64))
    return jax.tree_util.tree_map(
        lambda x: x + 1.0 + jax.random.uniform(next(keys), x.shape) if x.ndim else x + 7, state
    )


def _check_moments(before, after, reset):
    for b, a in zip(
        jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after), strict=True
    ):
        if b.ndim == 0:
            assert a == b  # Adam's count is not per Gaussian
            continue
        b, a = np.asarray(b), np.asarray(a)
        assert np.all(a[reset] == 0)
        np.testing.assert_array_equal(a[~reset], b[~reset])


@pytest.mark.parametrize(
    "opacity, copies, new_opacity, factor",
    [(0.8, 2, 0.55279, 0.89938), (0.5, 3, 0.20630, 0.93688), (0.95, 4, 0.52713, 0.77280)],
)
def test_relocation_update_closed_form(opacity, copies, new_opacity, factor):
    scales = jnp.array([[1.0, 2.0, 0.5]])
    new_o, new_s = mcmc.relocation_update(jnp.array([opacity]), scales, jnp.array([copies]))
    assert float(new_o[0]) == pytest.approx(new_opacity, abs=1e-4)
    np.testing.assert_allclose(np.asarray(new_s[0]), factor * np.asarray(scales[0]), atol=1e-4)


def test_relocation_update_matches_binomial_sum():
    grid = [(o, n) for o in (1e-3, 0.005, 0.3, 0.7, 0.99, 0.999999) for n in (1, 2, 5, 13, 51)]
    o = jnp.array([o for o, _ in grid], jnp.float32)
    n = jnp.array([n for _, n in grid])
    new_o, new_s = mcmc.relocation_update(o, jnp.ones((len(grid), 3)), n)
    for i, (oi, ni) in enumerate(grid):
        want_o, want_f = _eq9_reference(float(o[i]), ni)  # the float32 opacity, exactly
        assert float(new_o[i]) == pytest.approx(want_o, rel=1e-5, abs=1e-7), (oi, ni)
        assert float(new_s[i, 0]) == pytest.approx(want_f, rel=2e-6), (oi, ni)
    # N = 1 changes nothing; copies beyond max_copies are clamped; o in {0, 1} stays finite.
    np.testing.assert_allclose(np.asarray(new_o[n == 1]), np.asarray(o[n == 1]), rtol=1e-6)
    a = mcmc.relocation_update(jnp.array([0.9]), jnp.ones((1, 3)), jnp.array([200]), max_copies=51)
    b = mcmc.relocation_update(jnp.array([0.9]), jnp.ones((1, 3)), jnp.array([51]))
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    edge_o, edge_s = mcmc.relocation_update(
        jnp.array([0.0, 1.0]), jnp.ones((2, 3)), jnp.array([3, 3])
    )
    assert np.all(np.isfinite(edge_o)) and np.all(np.isfinite(edge_s))
    assert float(edge_s[0, 0]) == 1.0 and float(edge_o[1]) == 1.0


def test_sample_proportional():
    rng = np.random.default_rng(0)
    w = rng.random(300) * (np.arange(300) % 3 > 0)  # every third weight is zero
    idx = np.asarray(
        mcmc.sample_proportional(jax.random.key(0), jnp.asarray(w, jnp.float32), 200_000)
    )
    counts = np.bincount(idx, minlength=300)
    assert counts[w == 0].sum() == 0
    expected = 200_000 * w / w.sum()
    chi2 = np.sum((counts[w > 0] - expected[w > 0]) ** 2 / expected[w > 0])
    assert chi2 < 199 + 5 * math.sqrt(2 * 199)  # 199 degrees of freedom, ~5 sigma
    one = mcmc.sample_proportional(jax.random.key(1), jnp.zeros(10).at[4].set(1.0), 5)
    assert one.shape == (5,) and one.dtype == jnp.int32 and np.all(np.asarray(one) == 4)
    zeros = mcmc.sample_proportional(jax.random.key(1), jnp.zeros(10), 5)
    np.testing.assert_array_equal(zeros, np.zeros(5))  # all zero: argmax, i.e. index 0


def _numpy(g):
    return {k: np.asarray(v) for k, v in dataclasses.asdict(g).items()} | {
        "opacities": np.asarray(g.opacities),
        "scales": np.asarray(g.scales),
    }


def _check_copies(before, after, targets):
    """Each target slot of `after` is a copy of a live slot of `before`, and it and its source
    carry the Eq. 9 opacity and scale. Returns the mask of rewritten slots (targets, sources)."""
    b, a = _numpy(before), _numpy(after)
    targets = np.flatnonzero(targets)
    src = np.array([np.flatnonzero((b["means"] == a["means"][t]).all(1))[0] for t in targets])
    assert b["alive"][src].all() and (b["opacities"][src] > 0.005).all()  # live sources
    copies = 1 + np.bincount(src, minlength=len(b["alive"]))
    for t, s in zip(targets, src, strict=True):
        for k in PARAMS:  # target = source after the update (the means are unchanged)
            np.testing.assert_array_equal(a[k][t], a[k][s])
        want_o, want_f = _eq9_reference(float(b["opacities"][s]), int(copies[s]))
        assert a["opacities"][s] == pytest.approx(want_o, rel=1e-5)
        np.testing.assert_allclose(a["scales"][s], want_f * b["scales"][s], rtol=1e-5)
    touched = np.zeros(len(b["alive"]), bool)
    touched[targets] = touched[src] = True
    for k in PARAMS:  # every other slot is bit-identical
        np.testing.assert_array_equal(a[k][~touched], b[k][~touched])
    return touched


def test_relocate_moves_dead_onto_live_with_eq9():
    g = _make(64, 48)
    logits = g.opacity_logits.at[jnp.arange(0, 48, 4)].set(-8.0)  # 12 dead (o ~ 3e-4)
    g = dataclasses.replace(g, opacity_logits=logits)
    dead = np.asarray(g.alive & (g.opacities <= 0.005))
    moments = _adam_state(g)
    new, new_m, count = jax.jit(mcmc.relocate)(g, moments, jax.random.key(3))
    assert int(count) == dead.sum() == 12
    np.testing.assert_array_equal(np.asarray(new.alive), np.asarray(g.alive))
    assert np.all(np.asarray(new.opacities)[dead] > 0.005)
    touched = _check_copies(g, new, dead)
    _check_moments(moments, new_m, touched)


def test_grow_copies_live_sources_into_free_slots():
    g = _make(200, 120)
    free = ~np.asarray(g.alive)
    # Not-alive slots hold garbage: growth must overwrite it wholesale or leave the slot alone.
    nan_rows = {k: getattr(g, k).at[free].set(jnp.nan) for k in PARAMS}
    g = dataclasses.replace(g, **nan_rows)
    moments = _adam_state(g)
    new, new_m, count = jax.jit(mcmc.grow, static_argnums=3)(g, moments, jax.random.key(5), 1000)
    assert int(count) == int(1.05 * 120) - 120 == 6
    grown = np.asarray(new.alive) & free
    np.testing.assert_array_equal(np.flatnonzero(grown), np.arange(120, 126))  # first free slots
    touched = _check_copies(g, new, grown)
    for k in PARAMS:
        assert np.all(np.isfinite(np.asarray(getattr(new, k))[np.asarray(new.alive)]))
    _check_moments(moments, new_m, touched)


def test_grow_never_exceeds_cap_max():
    g, moments = _make(80, 30), _adam_state(_make(80, 30))
    grow = jax.jit(mcmc.grow, static_argnums=3)
    counts = []
    for i in range(25):
        g, moments, n = grow(g, moments, jax.random.key(i), 50)
        counts.append(int(g.num_alive))
        assert int(g.num_alive) <= 50
    assert counts[0] == 31 and counts[-1] == 50  # int(1.05 * 30) = 31, then up to the cap
    full, _, n = grow(g, moments, jax.random.key(99), 500)  # cap_max beyond capacity
    assert int(full.num_alive) <= 80


def test_noise_leaves_opaque_gaussians_in_place():
    g = _make(2, 2, opacity=np.array([0.99, 0.001]))
    g = dataclasses.replace(g, log_scales=jnp.full((2, 3), jnp.log(0.05)))
    new = mcmc.inject_noise(g, 1.6e-4, jax.random.key(0), noise_lr=5e5, min_opacity=0.005)
    moved = np.linalg.norm(np.asarray(new.means - g.means), axis=1)
    assert moved[1] > 1e-3  # transparent: moves by ~ lr * noise_lr * scale^2
    assert moved[0] < 1e-6 * moved[1] and moved[0] < 1e-6 * 0.05
    dead = dataclasses.replace(g, alive=jnp.array([True, False]))
    new = mcmc.inject_noise(dead, 1.6e-4, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(new.means[1]), np.asarray(g.means[1]))


def test_noise_is_the_gated_covariance_times_a_normal_draw():
    """delta = lr noise_lr sigmoid(-100 (o - 0.005)) Sigma eps with Sigma = R diag(s^2) R^T (R
    from scipy's quaternion, xyzw order), eps the normal draw of the same key."""
    from scipy.spatial.transform import Rotation

    quats = np.array([[0.8, 0.2, -0.4, 0.4], [0.3, -0.5, 0.1, 0.8]])
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    scales = np.array([[0.05, 0.01, 0.02], [0.03, 0.06, 0.004]])
    opac = np.array([0.001, 0.02])
    g = gaussians_lib.from_activated(
        means=np.zeros((2, 3)), quats=quats, scales=scales, opacities=opac,
        sh=np.zeros((2, 1, 3)), alive=np.ones(2, bool),
    )  # fmt: skip
    key = jax.random.key(3)
    new = mcmc.inject_noise(g, 1.6e-4, key, noise_lr=5e5, min_opacity=0.005)
    eps = np.asarray(jax.random.normal(key, (2, 3), jnp.float32), np.float64)
    for i in range(2):
        r = Rotation.from_quat(quats[i, [1, 2, 3, 0]]).as_matrix()
        sigma = r @ np.diag(scales[i] ** 2) @ r.T
        gate = 1.0 / (1.0 + np.exp(100.0 * (opac[i] - 0.005)))
        want = 1.6e-4 * 5e5 * gate * sigma @ eps[i]
        np.testing.assert_allclose(np.asarray(new.means[i]), want, rtol=1e-4, atol=1e-9)


def test_regularisers_count_alive_only():
    g = _make(10, 4)
    o, s = np.asarray(jax.nn.sigmoid(g.opacity_logits)), np.asarray(g.scales)
    assert float(mcmc.opacity_reg(g)) == pytest.approx(o[:4].mean(), rel=1e-6)
    assert float(mcmc.scale_reg(g)) == pytest.approx(s[:4].mean(), rel=1e-6)
    grad = jax.grad(lambda x: mcmc.opacity_reg(dataclasses.replace(g, opacity_logits=x)))(
        g.opacity_logits
    )
    assert np.all(np.asarray(grad)[4:] == 0) and np.all(np.asarray(grad)[:4] > 0)


def test_refine_schedule():
    cfg = mcmc.MCMCConfig()
    due = [s for s in range(0, 26_000, 50) if bool(mcmc.refine_due(cfg, jnp.asarray(s)))]
    assert due[0] == 600 and due[-1] == 24_900 and all(s % 100 == 0 for s in due)


STEP_CONFIG = mcmc.MCMCConfig(cap_max=90, refine_start_steps=0, refine_every_steps=2)


@jax.jit
@chex.assert_max_traces(n=1)
def _train_step(state, g, moments, step, key):
    """A jitted stand-in training step: opacities drift (some towards transparency), then MCMC."""
    k_perturb, k_step = jax.random.split(key)
    drift = 3.0 * jax.random.normal(k_perturb, g.opacity_logits.shape)
    g = dataclasses.replace(g, opacity_logits=g.opacity_logits + drift)
    return mcmc.step(STEP_CONFIG, state, g, moments, step, 1.6e-4, k_step)


@pytest.mark.parametrize("case", ["random", "all_transparent", "capacity_full", "none_alive"])
def test_many_steps_keep_shapes_finite_and_compile_once(case):
    cap = 96  # one capacity for all cases: the step compiles once for the whole module
    alive = {"random": 40, "all_transparent": 40, "capacity_full": cap, "none_alive": 0}[case]
    g = _make(cap, alive, seed=2, opacity=1e-4 if case == "all_transparent" else None)
    moments = _adam_state(g)
    shapes = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), (g, moments))

    chex.clear_trace_counter()
    state, relocated = mcmc.init_state(), 0
    for i in range(1, 21):
        state, g, moments = _train_step(state, g, moments, jnp.asarray(i), jax.random.key(i))
        assert int(g.num_alive) <= max(STEP_CONFIG.cap_max, alive)
        relocated += int(state.num_relocated) if i % 2 == 0 else 0
    assert jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), (g, moments)) == shapes
    live = np.asarray(g.alive)
    for leaf in jax.tree_util.tree_leaves((state, moments)) + [getattr(g, k)[live] for k in PARAMS]:
        assert np.all(np.isfinite(np.asarray(leaf)))
    for k in PARAMS:  # not-alive slots were initialised finite and must stay so
        assert np.all(np.isfinite(np.asarray(getattr(g, k))))
    if case == "none_alive":
        assert int(g.num_alive) == 0
    else:
        assert relocated > 0
    if case == "random":
        assert int(g.num_alive) > alive  # it grew
