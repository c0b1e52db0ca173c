"""The trainer's state pytree, its working capacity and its orbax checkpoints (auto-resume
from the workdir).

The state holds as many Gaussian slots as training needs next (`working_capacity`), not
`cap_max`: every per-Gaussian operation of a step (projection, binning, Adam, MCMC noise) pays
for dead slots, and a run that starts from a few thousand SfM points would otherwise spend most
of its time on the empty part of a cap_max-sized pytree. `pad_state` adds dead slots when MCMC
growth needs them (the step then compiles once more, for a few sizes per run); a checkpoint
restores at the capacity it was saved with. The checkpoint helpers serve FreshNet's trainer too.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from gsplat_jax import optim
from gsplat_jax.gaussians import map_slots, pad
from gsplat_jax.rendering import round_up_capacity


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    """Everything a resumed run needs to continue bit for bit.

    Attributes:
      params: dict of trainable Gaussian fields (see `optim.split`); alive: [N] bool.
      opt_state: optax state of params; corrections: [C, 6] pose corrections;
      pose_opt_state: optax state of the corrections; mcmc_state: `mcmc.MCMCState`;
      key: PRNG key; step: [] int32.
    """

    params: dict
    alive: jax.Array
    opt_state: object
    corrections: jax.Array
    pose_opt_state: object
    mcmc_state: object
    key: jax.Array
    step: jax.Array


def capacity_of(state: TrainState) -> int:
    """Number of Gaussian slots of `state`."""
    return int(state.alive.shape[0])


def working_capacity(num_alive: int, cap_max: int, grow_rate: float) -> int:
    """Slots for a splat of `num_alive` Gaussians and its next MCMC growth step:
    >= min(cap_max, floor((1 + grow_rate) num_alive)), rounded up to 2 sizes per octave
    (4096, 6144, 8192, 12288, ...) and never above cap_max."""
    needed = min(cap_max, int((1.0 + grow_rate) * num_alive) + 1)
    return min(cap_max, round_up_capacity(needed, steps_per_octave=2))


def pad_state(state: TrainState, capacity: int) -> TrainState:
    """`state` with `capacity` (>= its own) Gaussian slots: the new slots dead (as
    `gaussians.pad` makes them) with zero Adam moments; every existing slot keeps its index
    and its values."""
    n = capacity_of(state)
    if capacity == n:
        return state
    params, alive = optim.split(pad(optim.merge(state.params, state.alive), capacity))

    def pad_moment(leaf):
        return jnp.concatenate([leaf, jnp.zeros((capacity - n,) + leaf.shape[1:], leaf.dtype)])

    opt_state = map_slots(pad_moment, state.opt_state, n)
    return dataclasses.replace(state, params=params, alive=alive, opt_state=opt_state)


def checkpoint_manager(directory: str, config) -> ocp.CheckpointManager:
    """Keeps the last `config.keep_checkpoints` checkpoints in `directory` (one standard
    item, so that its metadata reads back in a new process)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True)
    return ocp.CheckpointManager(
        directory, options=options, item_handlers=ocp.StandardCheckpointHandler()
    )


def _to_saveable(state: TrainState):
    return dataclasses.replace(state, key=jax.random.key_data(state.key))


def save_args(state):
    """orbax save arguments for a state dataclass (its typed PRNG key `key` is stored as raw
    key data)."""
    return ocp.args.StandardSave(_to_saveable(state))


def restore_or_none(manager: ocp.CheckpointManager, template, slots: bool = False):
    """The latest checkpoint restored with the structure of `template` (a state dataclass with
    a PRNG `key`), or None if there is none. slots=True (a splat `TrainState`, of any
    capacity): the per-Gaussian leaves take the checkpoint's number of slots."""
    step = manager.latest_step()
    if step is None:
        return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _to_saveable(template))
    if slots:
        capacity, n = int(manager.item_metadata(step)["alive"].shape[0]), capacity_of(template)

        def resize(leaf):
            return jax.ShapeDtypeStruct((capacity,) + tuple(leaf.shape[1:]), leaf.dtype)

        abstract = dataclasses.replace(
            abstract,
            params=map_slots(resize, abstract.params, n),
            alive=resize(abstract.alive),
            opt_state=map_slots(resize, abstract.opt_state, n),
        )
    restored = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    return dataclasses.replace(restored, key=jax.random.wrap_key_data(restored.key))
