"""FreshNet training state stacked over a leading model axis, its sweep members and optimiser.

Several models (members) train in one vmapped step on the same batches: each member has its
own training occlusion limit (label filter) and seed (initialisation and the refiner's
proposal noise; the model has no dropout), so every leaf of the state has a leading axis M.
Checkpoints use `gsplat_jax.train_state`'s orbax helpers (the typed PRNG keys are stored as
raw key data).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from freshnet_jax.model import load_image_branch

MEMBER_FIELDS = ("train_occlusion_limit", "seed")


def sweep_members(config) -> list[dict]:
    """The members trained together, each dict(train_occlusion_limit=float, seed=int).

    config.sweep.members lists them (fields a member leaves out come from the scalar fields
    config.train_occlusion_limit and config.seed); when it is empty there is one member made of
    the scalar fields. config.sweep_index >= 0 keeps only that member.
    """
    rows = list(config.sweep.members) or [{}]
    members = []
    for i, row in enumerate(rows):
        unknown = set(row) - set(MEMBER_FIELDS)
        if unknown:
            raise ValueError(
                f"config.sweep.members[{i}] has unknown fields {sorted(unknown)} "
                f"(allowed: {', '.join(MEMBER_FIELDS)})"
            )
        member = {k: row.get(k, config[k]) for k in MEMBER_FIELDS}
        if not 0.0 <= float(member["train_occlusion_limit"]) <= 1.0:
            raise ValueError(
                f"config.sweep.members[{i}].train_occlusion_limit must be in [0, 1], "
                f"got {member['train_occlusion_limit']}"
            )
        members.append(
            dict(train_occlusion_limit=float(member["train_occlusion_limit"]),
                 seed=int(member["seed"]))
        )  # fmt: skip
    k = config.sweep_index
    if k >= 0:
        if k >= len(members):
            raise ValueError(f"config.sweep_index={k} but the sweep has {len(members)} members")
        members = [members[k]]
    return members


def make_optimizer(config) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Global-norm clipping, then Adam or AdamW on a linear-warmup + cosine schedule.

    config.optimizer: name ('adam' | 'adamw'), learning_rate, warmup_steps, final_lr_fraction,
    b1, b2, weight_decay (adamw only), clip_norm (0 = no clipping); the cosine spans
    config.max_steps.
    """
    o = config.optimizer
    warmup = min(o.warmup_steps, max(config.max_steps - 1, 0))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=o.learning_rate, warmup_steps=warmup,
        decay_steps=max(config.max_steps, warmup + 1),
        end_value=o.learning_rate * o.final_lr_fraction,
    )  # fmt: skip
    if o.name == "adamw":
        opt = optax.adamw(schedule, b1=o.b1, b2=o.b2, weight_decay=o.weight_decay)
    elif o.name == "adam":
        opt = optax.adam(schedule, b1=o.b1, b2=o.b2)
    else:
        raise ValueError(f"config.optimizer.name must be 'adam' or 'adamw', got {o.name!r}")
    if o.clip_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(o.clip_norm), opt)
    return opt, schedule


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    """Everything a resumed run needs to continue bit for bit; leaves have a leading axis M.

    Attributes:
      variables: flax variables ({'params': ..., other collections}), leaves [M, ...].
      opt_state: optax state of variables['params'], leaves [M, ...].
      key: [M] PRNG keys (a step's key = fold_in(key, step): the refiner's proposal noise).
      step: [] int32, steps done (shared by all members).
      best_variables: the variables at each member's best validation score, leaves [M, ...].
      best_metric: [M] float32 best validation neutral F1 (-1 before the first evaluation).
      best_step: [M] int32 step of best_variables (-1 before the first evaluation).
      best_threshold: [M] float32 score threshold chosen on validation with best_variables.
    """

    variables: dict
    opt_state: object
    key: jax.Array
    step: jax.Array
    best_variables: dict
    best_metric: jax.Array
    best_step: jax.Array
    best_threshold: jax.Array


def init_state(model, optimizer, members: list[dict], example_batch) -> TrainState:
    """Initialises one model per member (mapped over the per-member seeds).

    example_batch: a `Batch` of the shapes training uses (its values only shape the init).
    """
    seeds = jnp.asarray([m["seed"] for m in members], jnp.uint32)

    def init_one(seed):
        # Three keys, the middle one unused (it fed a dropout stream the model never had), so
        # that a seed keeps the keys it gave.
        k_params, _, k_train = jax.random.split(jax.random.key(seed), 3)
        # The initialisers draw from an "rbg" key made from k_params' bits: XLA compiles one
        # RngBitGenerator per parameter much faster than threefry's loop (the smoke model's
        # init_state 24 -> 9 s on the 2-core CPU); training keeps the threefry keys.
        k_params = jax.random.wrap_key_data(jax.random.bits(k_params, (4,), jnp.uint32), impl="rbg")
        variables = model.init({"params": k_params}, example_batch, train=False)
        return variables, optimizer.init(variables["params"]), k_train

    # lax.map, not vmap: rbg's bits under vmap differ from one key's alone, and a member must
    # initialise as it does trained alone (config.sweep_index).
    variables, opt_state, keys = jax.jit(lambda s: jax.lax.map(init_one, s))(seeds)
    m = len(members)
    return TrainState(
        variables=variables, opt_state=opt_state, key=keys, step=jnp.int32(0),
        best_variables=variables, best_metric=jnp.full((m,), -1.0, jnp.float32),
        best_step=jnp.full((m,), -1, jnp.int32), best_threshold=jnp.zeros((m,), jnp.float32),
    )  # fmt: skip


def with_image_branch(state: TrainState, path: str) -> TrainState:
    """`state` with every member's image branch (and its best copy) set to the weights in
    `path` (`model.save_image_branch`'s msgpack, or a pretrained CNN converted to it).

    Raises what `model.load_image_branch` raises: FileNotFoundError, or ValueError naming `path`
    when it is not such weights or its tree or a shape differs from the model's.
    """
    one = jax.tree.map(lambda x: x[0], state.variables["params"])
    loaded = load_image_branch(one, path)["image_branch"]
    m = state.best_metric.shape[0]
    params = dict(state.variables["params"])
    params["image_branch"] = jax.tree.map(lambda x: jnp.broadcast_to(x, (m, *x.shape)), loaded)
    variables = {**state.variables, "params": params}
    return dataclasses.replace(state, variables=variables, best_variables=variables)


@jax.jit
def update_best(state: TrainState, metric, threshold) -> TrainState:
    """Keeps each member's variables where its validation `metric` [M] beats its best so far."""
    better = metric > state.best_metric

    def pick(new, old):
        return jnp.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

    return dataclasses.replace(
        state,
        best_variables=jax.tree.map(pick, state.variables, state.best_variables),
        best_metric=jnp.where(better, metric, state.best_metric),
        best_step=jnp.where(better, state.step, state.best_step),
        best_threshold=jnp.where(better, threshold, state.best_threshold),
    )


def member_slice(tree, k: int):
    """Member k's slice of a stacked pytree (leaves [M, ...] -> [...])."""
    return jax.tree.map(lambda x: x[k], tree)


def read_checkpoint(workdir: str) -> tuple[int, dict]:
    """(step, state as nested dicts of numpy arrays) of the latest checkpoint of `workdir`,
    whatever the device topology that wrote it. Raises ValueError when there is none."""
    directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    if not os.path.isdir(directory):
        raise ValueError(f"{directory}: no checkpoints")
    manager = ocp.CheckpointManager(directory, item_handlers=ocp.StandardCheckpointHandler())
    step = manager.latest_step()
    if step is None:
        raise ValueError(f"{directory}: no checkpoints")
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here),
        manager.item_metadata(step),
    )
    raw = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    return step, jax.tree.map(np.asarray, raw)


def restore_best_variables(workdir: str) -> list[dict]:
    """Each member's best variables (numpy pytrees, for `train.predict`) from the latest
    checkpoint of `workdir`."""
    _, raw = read_checkpoint(workdir)
    num = raw["best_metric"].shape[0]
    return [member_slice(raw["best_variables"], k) for k in range(num)]
