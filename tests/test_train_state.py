"""Tests of the splat trainer's state: working capacity, padding, checkpoints across sizes."""

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from gsplat_jax import optim
from gsplat_jax.gaussians import from_points
from gsplat_jax.strategy import mcmc
from gsplat_jax.train_state import (
    TrainState,
    capacity_of,
    checkpoint_manager,
    pad_state,
    restore_or_none,
    save_args,
    working_capacity,
)


@pytest.mark.parametrize(
    "num_alive, cap_max, expected",
    [
        (1443, 300_000, 4096),  # the bust's SfM points: the smallest size
        (3900, 300_000, 4096),  # int(1.05 * 3900) + 1 = 4096 still fits
        (3901, 300_000, 6144),  # 4097: the next size (2 per octave)
        (5000, 300_000, 6144),
        (6000, 300_000, 8192),  # 6301
        (100_000, 300_000, 131_072),
        (290_000, 300_000, 300_000),  # never above cap_max
        (300, 2000, 2000),
    ],
)
def test_working_capacity(num_alive, cap_max, expected):
    assert working_capacity(num_alive, cap_max, 0.05) == expected
    # Always room for the next growth step, min(cap_max, floor(1.05 n)).
    assert expected >= min(cap_max, int(1.05 * num_alive))


def _state(capacity: int, num_points: int = 5) -> TrainState:
    rng = np.random.default_rng(0)
    g = from_points(rng.normal(size=(num_points, 3)), rng.uniform(size=(num_points, 3)),
                    capacity=capacity, sh_degree=1)  # fmt: skip
    params, alive = optim.split(g)
    optimizer = optim.make_optimizer(optim.LearningRates(), 1.0, 100)
    opt_state = optimizer.init(params)
    # Non-zero moments, as after some steps.
    grads = jax.tree.map(lambda x: jnp.ones_like(x) * 0.5, params)
    _, opt_state = optimizer.update(grads, opt_state, params)
    corrections = jnp.zeros((3, 6))
    return TrainState(
        params=params, alive=alive, opt_state=opt_state, corrections=corrections,
        pose_opt_state=optax.adam(1e-4).init(corrections), mcmc_state=mcmc.init_state(),
        key=jax.random.key(3), step=jnp.int32(7),
    )  # fmt: skip


def _per_slot_leaves(state: TrainState, n: int) -> list[np.ndarray]:
    leaves = jax.tree.leaves((state.params, state.alive, state.opt_state))
    return [np.asarray(x) for x in leaves if np.ndim(x) and np.shape(x)[0] == n]


def test_pad_state_keeps_slots_and_adds_dead_ones():
    state = _state(8)
    padded = pad_state(state, 12)
    assert capacity_of(padded) == 12
    old, new = _per_slot_leaves(state, 8), _per_slot_leaves(padded, 12)
    assert len(old) == len(new) == 5 + 1 + 2 * 5  # params, alive, Adam mu and nu
    for a, b in zip(old, new, strict=True):
        np.testing.assert_array_equal(b[:8], a)
    assert not np.asarray(padded.alive[8:]).any()
    moments = jax.tree.leaves(padded.opt_state)
    tails = [np.asarray(m)[8:] for m in moments if np.ndim(m) and np.shape(m)[0] == 12]
    assert tails and all(not t.any() for t in tails)
    np.testing.assert_array_equal(padded.params["quats"][8:], [[1, 0, 0, 0]] * 4)
    # Dead slots are invisible: the padded splat has the same opacities where it had slots.
    g = optim.merge(padded.params, padded.alive)
    assert float(jnp.max(g.opacities[8:])) == 0.0
    assert pad_state(state, 8) is state
    with pytest.raises(ValueError, match="smaller"):
        pad_state(state, 4)


@pytest.mark.parametrize("template_capacity", [6, 8, 16])
def test_checkpoint_restores_its_capacity(tmp_path, template_capacity):
    """A checkpoint saved at 12 slots restores at 12, whatever the template's size."""
    config = ml_collections.ConfigDict({"keep_checkpoints": 1})
    saved = pad_state(_state(8), 12)
    manager = checkpoint_manager(str(tmp_path / "ckpt"), config)
    manager.save(7, args=save_args(saved))
    manager.wait_until_finished()
    restored = restore_or_none(manager, _state(template_capacity), slots=True)
    manager.close()
    assert capacity_of(restored) == 12 and int(restored.step) == 7
    a = jax.tree.leaves(dataclasses.replace(saved, key=jax.random.key_data(saved.key)))
    b = jax.tree.leaves(dataclasses.replace(restored, key=jax.random.key_data(restored.key)))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_no_checkpoint_gives_none(tmp_path):
    config = ml_collections.ConfigDict({"keep_checkpoints": 1})
    manager = checkpoint_manager(str(tmp_path / "empty"), config)
    assert restore_or_none(manager, _state(8), slots=True) is None
    manager.close()
