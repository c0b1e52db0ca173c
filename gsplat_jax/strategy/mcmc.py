"""MCMC densification (Kheradmand et al. 2024, "3D Gaussian Splatting as Markov Chain Monte Carlo").

Pure, jit-able functions over a fixed-capacity `Gaussians` pytree, so that a training step that
calls them compiles once:

- `relocate`: live Gaussians whose opacity fell to `min_opacity` or below ("dead") are moved onto
  live ones sampled in proportion to opacity; each sampled source and its copies share
  the source's opacity and scale through the Eq. 9 update (`relocation_update`).
- `grow`: a `grow_rate` fraction more Gaussians, up to `cap_max`, is added into not-alive slots by
  the same sampling and update.
- `inject_noise`: positions perturbed by noise shaped by each covariance, scaled by the means'
  learning rate and gated by opacity (the SGLD noise term; opaque Gaussians barely move).
- `opacity_reg`, `scale_reg`: the paper's L1 regularisers on opacities and scales (weights 0.01).

The Adam first and second moments are reset to zero for every slot whose parameters were
rewritten (sampled sources and their copies). Defaults and the refine schedule follow the paper's
code (ubc-vision/3dgs-mcmc) and gsplat's `MCMCStrategy`: refine every 100 steps for
500 < step < 25000, noise every step.
"""

from __future__ import annotations

import dataclasses
import fractions
import math

import jax
import jax.numpy as jnp

from gsplat_jax.gaussians import Gaussians, map_slots
from gsplat_jax.projection import covariances

_OPACITY_EPS = float(jnp.finfo(jnp.float32).eps)
# Trapezoid nodes u = 0, h, ..., 6 for the Eq. 9 integral below; the integrand is even and
# decays like exp(-u^2), so the rule is float32-exact (checked against the binomial sum).
_QUAD_STEP = 0.25
_QUAD_NODES = 25


@dataclasses.dataclass(frozen=True)
class MCMCConfig:
    """Settings of MCMC densification (defaults: the MCMC paper and gsplat's MCMCStrategy).

    Attributes:
      cap_max: most alive Gaussians (further limited by the pytree's capacity).
      refine_start_steps, refine_stop_steps, refine_every_steps: relocation and growth run at
        steps with refine_start_steps < step < refine_stop_steps and step % every == 0.
      min_opacity: Gaussians with opacity <= this are dead and get relocated; also the floor of
        the Eq. 9 opacities and the centre of the noise gate.
      grow_rate: growth per refine step, n_alive -> min(cap_max, floor((1 + rate) n_alive)).
      noise_lr: noise scale relative to the means' learning rate.
      noise_stop_steps: no noise from this step on; -1 = never stop.
      max_copies: copies per source are clamped to this in Eq. 9 (gsplat's binomial table size).
      opacity_reg, scale_reg: weights of the L1 regularisers (applied by the trainer).
    """

    cap_max: int = 1_000_000
    refine_start_steps: int = 500
    refine_stop_steps: int = 25_000
    refine_every_steps: int = 100
    min_opacity: float = 0.005
    grow_rate: float = 0.05
    noise_lr: float = 5e5
    noise_stop_steps: int = -1
    max_copies: int = 51
    opacity_reg: float = 0.01
    scale_reg: float = 0.01


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MCMCState:
    """Counts of the latest refine step (int32 scalars), for logging and checkpoints."""

    num_relocated: jax.Array
    num_grown: jax.Array


def init_state() -> MCMCState:
    return MCMCState(num_relocated=jnp.zeros((), jnp.int32), num_grown=jnp.zeros((), jnp.int32))


def relocation_update(
    opacities: jax.Array, scales: jax.Array, copies: jax.Array, max_copies: int = 51
) -> tuple[jax.Array, jax.Array]:
    """Eq. 9: opacity and scale shared by a Gaussian and its copies, N Gaussians in all.

        p = new_opacity = 1 - (1 - o)^(1/N),    new_scale = o / D * scale,
        D = sum_{i=1..N} sum_{k=0..i-1} C(i-1, k) (-1)^k p^(k+1) / sqrt(k+1),

    so that N coincident copies render like the original. The alternating binomial sum cancels
    badly in float32 for opaque sources and many copies, so D is evaluated through the identity
    (hockey stick, then 1/sqrt(j) = 2/sqrt(pi) int_0^inf exp(-j u^2) du)

        D = sum_{j=1..N} C(N, j) (-1)^(j-1) p^j / sqrt(j)
          = 2/sqrt(pi) int_0^inf [1 - (1 - p exp(-u^2))^N] du,

    whose integrand is positive, by the trapezoid rule.

    Args:
      opacities: [K] in [0, 1]; scales: [K, 3]; copies: [K] integer N >= 1 (clamped to
        [1, max_copies] as gsplat does).

    Returns:
      new_opacities [K] (not clamped), new_scales [K, 3].
    """
    o = jnp.clip(opacities.astype(jnp.float32), 0.0, 1.0)
    n = jnp.clip(copies, 1, max_copies).astype(jnp.float32)
    new_o = -jnp.expm1(jnp.log1p(-o) / n)

    def add_node(m, acc):
        u = m.astype(jnp.float32) * _QUAD_STEP
        weight = jnp.where(m == 0, 0.5 * _QUAD_STEP, _QUAD_STEP)
        return acc - weight * jnp.expm1(n * jnp.log1p(-new_o * jnp.exp(-u * u)))

    denom = jax.lax.fori_loop(0, _QUAD_NODES, add_node, jnp.zeros_like(o))
    denom = denom * (2.0 / math.sqrt(math.pi))
    factor = jnp.where(denom > 0, o / jnp.where(denom > 0, denom, 1.0), 1.0)  # o -> 0: 1
    return new_o, scales * factor[:, None]


def sample_proportional(key: jax.Array, weights: jax.Array, num: int) -> jax.Array:
    """num i.i.d. indices with P(i) = weights[i] / sum(weights) (multinomial with replacement).

    Two-level inverse CDF (a block by its weight sum, then an index inside it) keeps float32
    cumulative sums accurate at millions of weights, where one long cumsum would round small
    weights away. Zero weights are never drawn; if all are zero the result is argmax(weights).

    Args:
      weights: [N] non-negative.
    Returns:
      [num] int32 indices.
    """
    n = weights.shape[0]
    block = max(1, math.isqrt(n - 1) + 1)
    num_blocks = -(-n // block)
    w = jnp.pad(jnp.maximum(weights, 0.0), (0, num_blocks * block - n))
    local = jnp.cumsum(w.reshape(num_blocks, block), axis=1)  # [B, M]
    block_sums = local[:, -1]
    block_cdf = jnp.cumsum(block_sums)
    k1, k2 = jax.random.split(key)
    u1 = jax.random.uniform(k1, (num,)) * block_cdf[-1]
    blk = jnp.minimum(jnp.searchsorted(block_cdf, u1, side="right"), num_blocks - 1)
    u2 = jax.random.uniform(k2, (num,)) * block_sums[blk]

    # Vectorised binary search for the first j with local[blk, j] > u2.
    def bisect(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) // 2
        right = local[blk, jnp.minimum(mid, block - 1)] <= u2
        return jnp.where(right, mid + 1, lo), jnp.where(right, hi, mid)

    start = (jnp.zeros((num,), jnp.int32), jnp.full((num,), block, jnp.int32))
    lo, _ = jax.lax.fori_loop(0, max(1, block.bit_length()), bisect, start)
    idx = jnp.minimum(blk * block + jnp.minimum(lo, block - 1), n - 1).astype(jnp.int32)
    # Float rounding can land on a zero weight at a block edge: fall back to the heaviest.
    return jnp.where(weights[idx] > 0, idx, jnp.argmax(weights).astype(jnp.int32))


def reset_moments(moments, mask: jax.Array):
    """Zeros the rows `mask` [N] of every array leaf whose leading dimension is N.

    `moments` is any pytree (e.g. optax Adam's mu and nu, or a whole optax state); leaves of
    another leading size (such as Adam's step count) are returned unchanged.
    """
    n = mask.shape[0]

    def reset(leaf):
        m = mask.reshape((n,) + (1,) * (leaf.ndim - 1))
        return jnp.where(m, jnp.zeros_like(leaf), leaf)

    return map_slots(reset, moments, n)


def _copy_with_eq9(g: Gaussians, moments, take, src, min_opacity, max_copies):
    """Slots `take` [N] become copies of live slots `src` [N]; Eq. 9 for sources and copies."""
    n = g.capacity
    picks = jnp.zeros((n,), jnp.int32).at[src].add(take.astype(jnp.int32))
    is_source = picks > 0
    new_o, new_s = relocation_update(g.opacities, g.scales, 1 + picks, max_copies)
    new_o = jnp.clip(new_o, min_opacity, 1.0 - _OPACITY_EPS)
    logits = jnp.where(is_source, jnp.log(new_o) - jnp.log1p(-new_o), g.opacity_logits)
    log_scales = jnp.where(is_source[:, None], jnp.log(new_s), g.log_scales)
    g = dataclasses.replace(g, opacity_logits=logits, log_scales=log_scales)

    def copy(leaf):
        return jnp.where(take.reshape((n,) + (1,) * (leaf.ndim - 1)), leaf[src], leaf)

    g = Gaussians(
        means=copy(g.means),
        quats=copy(g.quats),
        log_scales=copy(g.log_scales),
        opacity_logits=copy(g.opacity_logits),
        sh=copy(g.sh),
        alive=g.alive | take,
    )
    return g, reset_moments(moments, is_source | take)


def relocate(
    gaussians: Gaussians,
    moments,
    key: jax.Array,
    *,
    min_opacity: float = 0.005,
    max_copies: int = 51,
):
    """Moves dead Gaussians (alive, opacity <= min_opacity) onto live ones.

    Sources are sampled among the live, non-dead Gaussians in proportion to opacity; each
    source and its copies get the Eq. 9 opacity and scale; moments of sources and copies are
    zeroed. Not-alive slots are left alone (they are room for `grow`). Nothing moves if no
    Gaussian is live.

    Returns:
      (gaussians, moments, number relocated int32).
    """
    o = gaussians.opacities
    dead = gaussians.alive & (o <= min_opacity)
    live = gaussians.alive & ~dead
    src = sample_proportional(key, jnp.where(live, o, 0.0), gaussians.capacity)
    take = dead & jnp.any(live)
    g, moments = _copy_with_eq9(gaussians, moments, take, src, min_opacity, max_copies)
    return g, moments, jnp.sum(take, dtype=jnp.int32)


def _num_to_grow(num_alive: jax.Array, cap_max: int, grow_rate: float) -> jax.Array:
    """min(cap_max, floor((1 + grow_rate) n)) - n, >= 0, in exact integer arithmetic."""
    rate = fractions.Fraction(grow_rate).limit_denominator(1000)
    p, q = rate.numerator, rate.denominator
    n = num_alive.astype(jnp.int32)
    extra = (n // q) * p + ((n % q) * p) // q
    return jnp.clip(jnp.minimum(n + extra, cap_max) - n, 0, None)


def grow(
    gaussians: Gaussians,
    moments,
    key: jax.Array,
    cap_max: int,
    *,
    grow_rate: float = 0.05,
    min_opacity: float = 0.005,
    max_copies: int = 51,
):
    """Adds min(cap_max, floor((1 + grow_rate) n_alive)) - n_alive Gaussians.

    The new ones fill the first not-alive slots, as copies of alive Gaussians sampled in
    proportion to opacity, with the Eq. 9 update for sources and copies and their moments
    zeroed. `cap_max` is limited to the capacity.

    Returns:
      (gaussians, moments, number added int32).
    """
    cap = min(int(cap_max), gaussians.capacity)
    weights = gaussians.opacities  # 0 for not-alive slots
    num_new = jnp.where(jnp.sum(weights) > 0, _num_to_grow(gaussians.num_alive, cap, grow_rate), 0)
    free = ~gaussians.alive
    rank = jnp.cumsum(free) - 1  # rank of each free slot among the free ones
    take = free & (rank < num_new)
    src = sample_proportional(key, weights, gaussians.capacity)
    g, moments = _copy_with_eq9(gaussians, moments, take, src, min_opacity, max_copies)
    return g, moments, jnp.sum(take, dtype=jnp.int32)


def inject_noise(
    gaussians: Gaussians,
    lr_means: jax.Array | float,
    key: jax.Array,
    *,
    noise_lr: float = 5e5,
    min_opacity: float = 0.005,
) -> Gaussians:
    """SGLD noise: means += lr noise_lr sigmoid(-k (o - t)) Sigma eps, eps ~ N(0, I), k = 100,
    t = min_opacity, Sigma = R S S^T R^T the Gaussian's covariance; alive slots only."""
    o = gaussians.opacities
    gate = jax.nn.sigmoid(-100.0 * (o - min_opacity))
    eps = jax.random.normal(key, gaussians.means.shape, gaussians.means.dtype)
    cov = covariances(gaussians.quats, gaussians.scales)
    delta = jnp.einsum("nij,nj->ni", cov, eps) * (gate * lr_means * noise_lr)[:, None]
    delta = jnp.where(gaussians.alive[:, None], delta, 0.0)
    return dataclasses.replace(gaussians, means=gaussians.means + delta)


def refine_due(config: MCMCConfig, step: jax.Array) -> jax.Array:
    """Whether relocation and growth run at `step` (works on traced steps)."""
    return (
        (step > config.refine_start_steps)
        & (step < config.refine_stop_steps)
        & (step % config.refine_every_steps == 0)
    )


def step(
    config: MCMCConfig,
    state: MCMCState,
    gaussians: Gaussians,
    moments,
    step: jax.Array,
    lr_means: jax.Array | float,
    key: jax.Array,
):
    """One MCMC strategy step, after the optimiser update (as gsplat's step_post_backward).

    At refine steps: `relocate` then `grow`; at every step before `noise_stop_steps`:
    `inject_noise`. Static shapes throughout; jit with `config` static (it is hashable).

    Returns:
      (state, gaussians, moments).
    """
    k_relocate, k_grow, k_noise = jax.random.split(key, 3)
    step = jnp.asarray(step)

    def refine(args):
        g, m = args
        g, m, n_rel = relocate(
            g, m, k_relocate, min_opacity=config.min_opacity, max_copies=config.max_copies
        )
        g, m, n_new = grow(
            g,
            m,
            k_grow,
            config.cap_max,
            grow_rate=config.grow_rate,
            min_opacity=config.min_opacity,
            max_copies=config.max_copies,
        )
        return g, m, MCMCState(num_relocated=n_rel, num_grown=n_new)

    def keep(args):
        return (*args, state)

    gaussians, moments, state = jax.lax.cond(
        refine_due(config, step), refine, keep, (gaussians, moments)
    )
    noise_on = (config.noise_stop_steps < 0) | (step < config.noise_stop_steps)
    gaussians = inject_noise(
        gaussians,
        jnp.where(noise_on, lr_means, 0.0),
        k_noise,
        noise_lr=config.noise_lr,
        min_opacity=config.min_opacity,
    )
    return state, gaussians, moments


def opacity_reg(gaussians: Gaussians) -> jax.Array:
    """Mean opacity over alive slots (the MCMC opacity regulariser)."""
    count = jnp.maximum(gaussians.num_alive, 1)
    return jnp.sum(gaussians.opacities) / count


def scale_reg(gaussians: Gaussians) -> jax.Array:
    """Mean scale (std dev, over the 3 axes) over alive slots (the MCMC scale regulariser)."""
    count = jnp.maximum(gaussians.num_alive, 1)
    per = jnp.where(gaussians.alive, jnp.mean(gaussians.scales, axis=-1), 0.0)
    return jnp.sum(per) / count
