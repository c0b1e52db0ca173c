"""The Gaussians pytree: raw parameters at fixed capacity with an alive mask.

Raw parameters (log-scales, logit-opacities) are what training optimises; the properties give
the activated values the renderer takes (scales as standard deviations, opacities in [0, 1]).
Dead slots render as fully transparent, so the capacity, and every jitted shape, stays fixed.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gsplat_jax import sh as sh_lib


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gaussians:
    """N Gaussian slots.

    Attributes:
      means: [N, 3] world centres (metres).
      quats: [N, 4] wxyz rotations (unnormalised).
      log_scales: [N, 3] log standard deviations.
      opacity_logits: [N] logit opacities.
      sh: [N, K, 3] SH coefficients, K = (degree + 1)^2; sh[:, 0] is the DC term.
      alive: [N] bool; dead slots are invisible.
    """

    means: jax.Array
    quats: jax.Array
    log_scales: jax.Array
    opacity_logits: jax.Array
    sh: jax.Array
    alive: jax.Array

    @property
    def capacity(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return sh_lib.sh_degree_from_bases(self.sh.shape[1])

    @property
    def scales(self) -> jax.Array:
        """[N, 3] standard deviations."""
        return jnp.exp(self.log_scales)

    @property
    def opacities(self) -> jax.Array:
        """[N] opacities in [0, 1], 0 for dead slots."""
        return jnp.where(self.alive, jax.nn.sigmoid(self.opacity_logits), 0.0)

    @property
    def num_alive(self) -> jax.Array:
        return jnp.sum(self.alive)


def from_activated(means, quats, scales, opacities, sh, alive=None) -> Gaussians:
    """Gaussians from renderer-space values. scales: [N, 3] std devs, opacities: [N] in (0, 1),
    sh: [N, K, 3] or [N, 3] (DC colour coefficients)."""
    sh = jnp.asarray(sh, jnp.float32)
    if sh.ndim == 2:
        sh = sh[:, None, :]
    opac = jnp.clip(jnp.asarray(opacities, jnp.float32), 1e-6, 1 - 1e-6)
    n = sh.shape[0]
    return Gaussians(
        means=jnp.asarray(means, jnp.float32),
        quats=jnp.asarray(quats, jnp.float32),
        log_scales=jnp.log(jnp.asarray(scales, jnp.float32)),
        opacity_logits=jnp.log(opac) - jnp.log1p(-opac),
        sh=sh,
        alive=jnp.ones((n,), bool) if alive is None else jnp.asarray(alive, bool),
    )


def from_points(
    points: np.ndarray,
    rgb: np.ndarray,
    *,
    capacity: int | None = None,
    sh_degree: int = 3,
    opacity: float = 0.5,
    scale_multiplier: float = 1.0,
) -> Gaussians:
    """Isotropic Gaussians on points (e.g. SfM points), padded with dead slots to `capacity`.

    Scale = mean distance to the 3 nearest neighbours; colour from `rgb` (uint8 or [0, 1]).

    Args:
      points: [P, 3]; rgb: [P, 3] (uint8, or float in [0, 1]).
      capacity: number of slots >= P (default P).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float32)
    p = points.shape[0]
    capacity = p if capacity is None else capacity
    if capacity < p:
        raise ValueError(f"capacity {capacity} is smaller than the {p} points")
    rgb = np.asarray(rgb)
    if np.issubdtype(rgb.dtype, np.integer) or rgb.max(initial=0.0) > 1.0:
        rgb = rgb.astype(np.float32) / 255.0  # 8-bit colours (by dtype, or by range for floats)
    rgb = rgb.astype(np.float32).reshape(p, 3)
    k = min(4, p)
    if k > 1:
        dist, _ = cKDTree(points).query(points, k=k)
        mean_dist = dist[:, 1:].mean(axis=1)
    else:
        mean_dist = np.full((p,), 0.01, np.float32)
    scale = np.maximum(mean_dist, 1e-7) * scale_multiplier
    sh = np.zeros((p, sh_lib.num_sh_bases(sh_degree), 3), np.float32)
    sh[:, 0] = sh_lib.rgb_to_sh0(rgb)
    quats = np.zeros((p, 4), np.float32)
    quats[:, 0] = 1.0
    alive = from_activated(
        means=points, quats=quats, scales=np.repeat(scale[:, None], 3, 1),
        opacities=np.full((p,), opacity), sh=sh,
    )  # fmt: skip
    return pad(alive, capacity)


# What a dead slot holds: unit quaternion, 1 mm scales, opacity 1e-6, zero SH (never rendered).
_DEAD_LOG_SCALE = float(np.log(1e-3))
_DEAD_LOGIT = float(np.log(1e-6) - np.log1p(-1e-6))


def pad(gaussians: Gaussians, capacity: int) -> Gaussians:
    """`gaussians` followed by dead slots up to `capacity` (>= its capacity); the slots it had
    keep their indices."""
    n = gaussians.capacity
    if capacity < n:
        raise ValueError(f"capacity {capacity} is smaller than the {n} slots")
    extra = capacity - n

    def grow(leaf, value):
        tail = jnp.full((extra,) + leaf.shape[1:], value, leaf.dtype)
        return jnp.concatenate([leaf, tail])

    quats = jnp.zeros((extra, 4), gaussians.quats.dtype).at[:, 0].set(1.0)
    return Gaussians(
        means=grow(gaussians.means, 0.0),
        quats=jnp.concatenate([gaussians.quats, quats]),
        log_scales=grow(gaussians.log_scales, _DEAD_LOG_SCALE),
        opacity_logits=grow(gaussians.opacity_logits, _DEAD_LOGIT),
        sh=grow(gaussians.sh, 0.0),
        alive=grow(gaussians.alive, False),
    )


def map_slots(fn, tree, n: int):
    """`fn` applied to the leaves of `tree` with leading dimension n, one row per Gaussian slot
    (such as optax's Adam moments); other leaves (step counts) are returned unchanged."""

    def apply(leaf):
        if not hasattr(leaf, "shape") or len(leaf.shape) == 0 or leaf.shape[0] != n:
            return leaf
        return fn(leaf)

    return jax.tree_util.tree_map(apply, tree)
