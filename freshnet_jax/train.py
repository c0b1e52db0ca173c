"""FreshNet training: `train_and_evaluate(config, workdir)` and `predict(...)`.

Several models (sweep members, `train_state.sweep_members`) train together in one jitted step,
vmapped over a leading model axis: every member sees the same batch but keeps the labels up to
its own training occlusion limit, and has its own seed. The batch is sharded over the 'data'
axis of a mesh of all devices (parameters replicated), so the same code runs data parallel on
any number of devices, and on several hosts once `jax.distributed.initialize()` has run
(`experiments/distributed.py`): every process then loads the same global batch (the loader is
deterministic) and places its own devices' rows; process 0 alone writes metrics and results,
orbax coordinates the checkpoints. optax Adam/AdamW with clipping and warmup + cosine; orbax
checkpoints resume automatically from the workdir; the validation split is evaluated every
config.eval_every_steps and each member keeps its best variables by validation neutral F1.
At the end the best variables of each member are evaluated on the test split at
config.test_occlusion_limit.

Writes WORKDIR/metrics.jsonl (train/..., eval/...; with several members
train/member_k/... and eval/member_k/...), WORKDIR/checkpoints/ and
WORKDIR/eval/test_metrics.json (one member: one dict; several: a list, and also
WORKDIR/eval/member_k/test_metrics.json).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from freshnet_jax import data, losses, metrics, postprocess
from freshnet_jax.model import FreshNet, refine
from freshnet_jax.train_state import (
    TrainState,
    init_state,
    make_optimizer,
    sweep_members,
    update_best,
    with_image_branch,
)
from gsplat_jax.io import atomic
from gsplat_jax.progress import MetricsWriter, ProgressBar, to_jsonable
from gsplat_jax.train_state import checkpoint_manager, restore_or_none, save_args
from orchard.dataset import Dataset, read_dataset


def data_mesh() -> Mesh:
    """A 1-D mesh with axis 'data' over all devices (of every process)."""
    return Mesh(np.asarray(jax.devices()), ("data",))


def _is_writer() -> bool:
    """Whether this process writes files (process 0 of a multi-host run; always otherwise)."""
    return jax.process_index() == 0


def _place(tree, sharding):
    """Global arrays from the host values `tree` (the same on every process), each process
    filling the shards of its own devices."""

    def one(x):
        if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)))
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


def _check_batch_size(batch_size: int, mesh: Mesh, name: str) -> None:
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(
            f"config.{name}={batch_size} does not divide evenly over {n} devices; "
            f"use a multiple of {n}"
        )


def _shard_batch(batch, mesh: Mesh):
    """Places a numpy `Batch` on the mesh, split along its leading (sample) axis."""
    return _place(batch, NamedSharding(mesh, PartitionSpec("data")))


def _replicate(tree, mesh: Mesh):
    return _place(tree, NamedSharding(mesh, PartitionSpec()))


def _epoch_seed(seed: int, epoch: int) -> int:
    """Shuffling / augmentation seed of an epoch: a function of (seed, epoch) only, so a resumed
    run replays the same batches."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def train_batches(dataset: Dataset, config, start_step: int):
    """Training batches (numpy `Batch`) from step `start_step` on, forever.

    Epoch e is shuffled and augmented with `_epoch_seed(config.seed, e)`; a resume at step s
    starts at batch s mod steps_per_epoch of epoch s // steps_per_epoch.
    """
    steps_per_epoch = len(dataset.split("train")) // config.data.batch_size
    if steps_per_epoch == 0:
        raise ValueError(
            f"{dataset.path}: the train split has {len(dataset.split('train'))} samples, fewer "
            f"than config.data.batch_size={config.data.batch_size}"
        )
    epoch, skip = divmod(start_step, steps_per_epoch)
    while True:
        it = data.batches(
            dataset, "train", config, seed=_epoch_seed(config.seed, epoch),
            augment=True, shuffle=True, drop_remainder=True,
        )  # fmt: skip
        yield from itertools.islice(it, skip, steps_per_epoch)
        epoch, skip = epoch + 1, 0


def make_train_step(model, optimizer, schedule, loss_config, mesh: Mesh):
    """The jitted step (state, limits [M], batch) -> (state, metrics {name: [M]}), vmapped over
    the members; the batch is shared by all of them."""

    def member_step(variables, opt_state, key, step, limit, batch):
        rest = {k: v for k, v in variables.items() if k != "params"}

        step_key = jax.random.fold_in(key, step)
        proposals = None
        if loss_config.model.refine.enabled:
            proposals = losses.refine_proposals(batch, jax.random.fold_in(step_key, 1), loss_config)

        def loss_of(params):
            outputs, new_rest = model.apply(
                {"params": params, **rest}, batch, train=True, proposals=proposals,
                mutable=list(rest),
            )  # fmt: skip
            loss, aux = losses.loss_fn(outputs, batch, limit, loss_config)
            return loss, (aux, new_rest)

        (loss, (aux, new_rest)), grads = jax.value_and_grad(loss_of, has_aux=True)(
            variables["params"]
        )
        updates, opt_state = optimizer.update(grads, opt_state, variables["params"])
        params = optax.apply_updates(variables["params"], updates)
        out = dict(aux, loss=loss, grad_norm=optax.tree.norm(grads))
        return {"params": params, **new_rest}, opt_state, out

    vstep = jax.vmap(member_step, in_axes=(0, 0, 0, None, 0, None))
    replicated = NamedSharding(mesh, PartitionSpec())

    @jax.jit
    def train_step(state: TrainState, limits, batch):
        variables, opt_state, out = vstep(
            state.variables, state.opt_state, state.key, state.step, limits, batch
        )
        out["learning_rate"] = jnp.broadcast_to(schedule(state.step), limits.shape)
        state = dataclasses.replace(
            state, variables=variables, opt_state=opt_state, step=state.step + 1
        )
        return jax.lax.with_sharding_constraint((state, out), replicated)

    return train_step


def make_forward(model, config, nms: bool = True):
    """Jitted (stacked variables [M, ...], batch) -> `postprocess.Detections` [M, B, ...]: the
    first stage's candidates, their boxes refined and rescored where model.refine.enabled, then
    NMS (D = post.max_detections). With post.flip_test both stages also run on the mirrored
    batch and their outputs are averaged with it (`postprocess.mean_outputs_with_mirrored`,
    `mean_refined_with_mirrored`): twice the inference cost. nms=False: the candidates NMS
    would see (K = post.pre_nms_topk, sorted by score), for analysing what decoding loses."""

    flip = bool(config.post.flip_test)
    symmetric = config.loss.axis_loss == "abs_cos"  # the flip's axes averaged sign-blind

    def member_candidates(v, batch):
        mirrored = data.mirror_batch(batch) if flip else None
        outputs = model.apply(v, batch, train=False)
        if flip:
            outputs = postprocess.mean_outputs_with_mirrored(
                outputs, model.apply(v, mirrored, train=False), symmetric
            )
        cand = postprocess.candidates(outputs, config)
        if config.model.refine.enabled:
            refined = refine(config, v["params"], batch, cand.centers)
            if flip:
                refined = postprocess.mean_refined_with_mirrored(
                    refined,
                    refine(config, v["params"], mirrored, cand.centers * data.MIRROR),
                    symmetric,
                )
            cand = postprocess.with_refined(cand, refined, config.post.refine_score_weight)
        return cand

    def forward(variables, batch):
        cand = jax.vmap(member_candidates, in_axes=(0, None))(variables, batch)
        if not nms:
            return cand
        # NMS over members and samples as one batch: the IoU is much slower under vmap.
        m, b = cand.scores.shape[:2]
        flat = jax.tree.map(lambda x: x.reshape((m * b,) + x.shape[2:]), cand)
        det = postprocess.suppress(flat, config)
        return jax.tree.map(lambda x: x.reshape((m, b) + x.shape[1:]), det)

    return jax.jit(forward)


def predict_members(
    forward, variables, config, dataset: Dataset, split: str, mesh: Mesh
) -> list[list[tuple[metrics.Predictions, object]]]:
    """Detections of every member on every image of `split`, paired with the image's labels
    (all instances; `metrics.evaluate` applies the occlusion limit). -> [M][images]."""
    samples = dataset.split(split)
    bs = config.data.batch_size
    num = jax.tree.leaves(variables)[0].shape[0]
    out: list[list] = [[] for _ in range(num)]
    it = data.batches(
        dataset, split, config, seed=config.seed, augment=False, shuffle=False,
        drop_remainder=False,
    )  # fmt: skip
    start = 0
    for batch in it:
        n = jax.tree.leaves(batch)[0].shape[0]
        if n < bs:  # pad the last batch (repeating its last sample) so nothing recompiles
            pad = bs - n
            batch = jax.tree.map(lambda x, pad=pad: np.concatenate([x] + [x[-1:]] * pad), batch)
        det = forward(variables, _shard_batch(batch, mesh))
        det = multihost_utils.process_allgather(det, tiled=True)  # the global batch, as numpy
        for i in range(n):
            labels = dataset.labels(samples[start + i])
            for m in range(num):
                keep = np.asarray(det.valid[m, i], bool)
                pred = metrics.Predictions(
                    centers=np.asarray(det.centers[m, i][keep], np.float64),
                    sizes=np.asarray(det.sizes[m, i][keep], np.float64),
                    rotations=np.asarray(det.rotations[m, i][keep], np.float64),
                    axes=np.asarray(det.axes[m, i][keep], np.float64),
                    scores=np.asarray(det.scores[m, i][keep], np.float64),
                )
                out[m].append((pred, labels))
        start += n
    if start != len(samples):
        raise ValueError(
            f"{dataset.path}: data.batches gave {start} samples of split {split!r}, "
            f"expected {len(samples)}"
        )
    return out


_FORWARDS: dict = {}


def predict(
    params, config, dataset: Dataset, split: str, nms: bool = True
) -> list[tuple[metrics.Predictions, object]]:
    """One model's detections on every image of `split`, each paired with its `Labels`.

    params: the flax variables of one model ({'params': ...}, e.g. an entry of
    `train_state.restore_best_variables(workdir)`). nms=False: the candidates before NMS
    (`make_forward`). -> [(Predictions, Labels)] per image, in the split's file order.
    """
    mesh = data_mesh()
    # make_forward reads data, model, post and the axis loss (the flip test's axis average).
    parts = [config[k].to_dict() for k in ("data", "model", "post")]
    key = json.dumps(parts + [config.loss.axis_loss, nms], default=str)
    if key not in _FORWARDS:  # one compilation for every model of a sweep
        _FORWARDS[key] = make_forward(FreshNet(config), config, nms)
    forward = _FORWARDS[key]
    stacked = _replicate(jax.tree.map(lambda x: np.asarray(x)[None], params), mesh)
    return predict_members(forward, stacked, config, dataset, split, mesh)[0]


def constant_axis(dataset: Dataset, occlusion_limit: float) -> np.ndarray | None:
    """[3] the mean label axis (camera frame, normalised) of the train split at a limit: the
    constant-axis baseline of the angle errors. None, with a warning, when there is none (no
    train label at the limit, or their axes cancel out): the baseline is then NaN in the
    metrics, and the run goes on."""
    axes = [dataset.labels(s, occlusion_limit).axis for s in dataset.split("train")]
    mean = np.concatenate(axes).reshape(-1, 3).sum(axis=0)
    norm = np.linalg.norm(mean)
    if norm < 1e-9:
        logging.warning(
            "%s: no train labels at occlusion <= %s (or their axes cancel out): no constant-axis "
            "baseline (NaN in the metrics)", dataset.path, occlusion_limit
        )  # fmt: skip
        return None
    return mean / norm


def _prefix(name: str, k: int, num: int) -> str:
    return f"{name}/" if num == 1 else f"{name}/member_{k}/"


def _scalars(d: dict) -> dict:
    return {k: float(v) for k, v in d.items() if isinstance(v, int | float | np.number)}


class _Throughput:
    """Training samples per second from `start` (after a run's compiling first step) on, with
    the evaluations' time left out. Read it only when the device has finished the step."""

    def __init__(self, batch_size: int):
        self.batch_size, self.start_time, self.start_step, self.excluded = batch_size, None, 0, 0.0

    def start(self, step: int) -> None:
        self.start_time, self.start_step = time.perf_counter(), step

    def exclude(self, seconds: float) -> None:
        self.excluded += seconds if self.start_time is not None else 0.0

    def value(self, step: int) -> float | None:
        if self.start_time is None or step <= self.start_step:
            return None
        elapsed = time.perf_counter() - self.start_time - self.excluded
        return self.batch_size * (step - self.start_step) / elapsed


def evaluate_members(forward, state, config, dataset, split, members, axes, mesh, best):
    """Metrics of every member on `split` at config.test_occlusion_limit (and
    config.test_truncation_limit), one dict each.

    best=False (validation): the current variables, at the score threshold that maximises
    neutral F1, the metric that picks the best checkpoint, on this split (`metrics`
    'best_neutral_threshold'; metrics.DEFAULT_SCORE_THRESHOLD while no detection is a true
    positive). best=True (test): each member's best variables at the
    threshold chosen with them on validation (state.best_threshold).
    """
    variables = state.best_variables if best else state.variables
    images = predict_members(forward, variables, config, dataset, split, mesh)
    results = []
    for k in range(len(members)):
        records = metrics.image_records(
            images[k], config.test_occlusion_limit, truncation_limit=config.test_truncation_limit
        )
        if best:
            threshold = float(state.best_threshold[k])
        else:
            tuned = metrics.evaluate_records(records)
            threshold = tuned["best_neutral_threshold"]
            if not tuned["best_neutral_f1"] > 0:  # no true positive: no threshold to tune
                threshold = metrics.DEFAULT_SCORE_THRESHOLD
        results.append(
            metrics.evaluate_records(records, score_threshold=threshold, constant_axis=axes[k])
        )
    return results


def _write_test_metrics(folder: str, members: list[dict]) -> None:
    """folder/test_metrics.json (one member: its dict; several: the list, and each in
    folder/member_k/test_metrics.json)."""
    os.makedirs(folder, exist_ok=True)
    if len(members) > 1:
        for k, r in enumerate(members):
            os.makedirs(os.path.join(folder, f"member_{k}"), exist_ok=True)
            path = os.path.join(folder, f"member_{k}", "test_metrics.json")
            atomic.write_json(path, r, indent=2, sort_keys=True)
    doc = members[0] if len(members) == 1 else members
    atomic.write_json(os.path.join(folder, "test_metrics.json"), doc, indent=2, sort_keys=True)


def _last_wall_seconds(rows: list[dict]) -> float:
    """The largest train/ or eval/ wall_seconds of metrics.jsonl's `rows` (0 if none): where a
    resumed run's clock goes on."""
    walls = [float(v) for row in rows for k, v in row.items() if k.endswith("/wall_seconds")]
    return max(walls, default=0.0)


def train_and_evaluate(
    config: ml_collections.ConfigDict, workdir: str, stop_at_step: int | None = None
) -> dict:
    """Trains the sweep members on config.dataset and tests each one's best checkpoint.

    `stop_at_step` ends the run early (checkpointed; a later call resumes it) while the
    schedule still spans config.max_steps. Returns, for one member, its test metrics (the
    eval/test_metrics.json dict), and always 'members' (one test dict per member), 'steps' and
    'samples_per_second' (training samples per second, data loading included, the compiling
    first step and the evaluations excluded). A run stopped early has no test metrics yet
    ('members' is empty and nothing is written to eval/). The wall seconds of metrics.jsonl
    count from the run's start, resumes included (a resumed run goes on from its last row's);
    'samples_per_second' is of this call alone.
    """
    if not config.dataset:
        raise ValueError("config.dataset is empty: set --config.dataset=PATH (a dataset folder)")
    workdir = os.path.abspath(workdir)
    os.makedirs(workdir, exist_ok=True)
    dataset = read_dataset(os.path.expanduser(config.dataset))
    members = sweep_members(config)
    num = len(members)
    mesh, bs = data_mesh(), config.data.batch_size
    _check_batch_size(bs, mesh, "data.batch_size")
    logging.info("dataset %s: %s samples; %d member(s) %s; %d device(s)", dataset.path,
                 {s: len(dataset.split(s)) for s in dataset.info["splits"]}, num, members,
                 mesh.devices.size)  # fmt: skip
    axes = [constant_axis(dataset, m["train_occlusion_limit"]) for m in members]
    crowded, dropped = data.labels_over_cap(dataset, "train", config)
    if crowded:
        logging.warning("%s: %d train samples have more than data.max_labels=%d labels; their "
                        "%d most occluded extra labels train as background (raise "
                        "--config.data.max_labels to keep them)", dataset.path, crowded,
                        config.data.max_labels, dropped)  # fmt: skip
    limits = _replicate(np.asarray([m["train_occlusion_limit"] for m in members], np.float32), mesh)

    model = FreshNet(config)
    optimizer, schedule = make_optimizer(config)
    example = next(train_batches(dataset, config, 0))
    state = init_state(model, optimizer, members, example)
    if config.image_weights:  # a resumed run restores its trained weights over these below
        state = with_image_branch(state, os.path.expanduser(config.image_weights))
    state = _replicate(state, mesh)
    manager = checkpoint_manager(os.path.join(workdir, "checkpoints"), config)
    try:
        restored = restore_or_none(manager, state)
    except ValueError as e:
        raise ValueError(
            f"{workdir}/checkpoints: cannot resume from it with this config ({num} member(s), "
            f"this model and optimiser); use a new workdir ({e})"
        ) from e
    if restored is not None:
        state = restored
        logging.info("resumed from step %d", int(state.step))
    train_step = make_train_step(model, optimizer, schedule, config, mesh)
    forward = make_forward(model, config)

    writer = MetricsWriter(os.path.join(workdir, "metrics.jsonl"), enabled=_is_writer())
    kept = writer.truncate_after(int(state.step))
    # Wall seconds count from the run's start across resumes: on from the last row kept.
    offset = _last_wall_seconds(kept) if restored is not None else 0.0
    last = config.max_steps if stop_at_step is None else min(stop_at_step, config.max_steps)
    step = int(state.step)
    bar, meter, shown = ProgressBar(last, start=step, enabled=_is_writer()), _Throughput(bs), {}
    batch_iter = train_batches(dataset, config, step)
    t_run, in_flight = time.perf_counter() - offset, None
    while step < last:
        batch = _shard_batch(next(batch_iter), mesh)
        state, out = train_step(state, limits, batch)  # dispatched; runs while we go on
        step += 1
        if in_flight is not None:  # keep at most one step in flight
            jax.block_until_ready(in_flight)
        in_flight = out
        if meter.start_time is None:  # the first step of a run compiles: not timed
            jax.block_until_ready(out)
            meter.start(step)
        if step % config.log_every_steps == 0 or step == last:
            out = jax.device_get(out)
            shown = dict(loss=float(np.mean(out["loss"])))
            row = {"train/wall_seconds": time.perf_counter() - t_run}
            for k in range(num):
                row.update({_prefix("train", k, num) + n: v[k] for n, v in out.items()})
            if num > 1:
                row.update({f"train/{n}": float(np.mean(v)) for n, v in out.items()})
            if meter.value(step) is not None:
                row["train/samples_per_second"] = meter.value(step)
            writer.write(step, **row)
        # Evaluation depends on the step only (not on where a run stops), so resumes replay it.
        if step % config.eval_every_steps == 0 or step == config.max_steps:
            t_eval = time.perf_counter()
            results = evaluate_members(
                forward, state, config, dataset, config.eval_split, members, axes, mesh, False
            )
            row = {"eval/wall_seconds": time.perf_counter() - t_run}
            for k, r in enumerate(results):
                row.update({_prefix("eval", k, num) + n: v for n, v in _scalars(r).items()})
            writer.write(step, **row)
            score = np.nan_to_num([r["neutral_f1"] for r in results], nan=0.0)
            threshold = [r["score_threshold"] for r in results]
            state = update_best(state, jnp.asarray(score, jnp.float32),
                                jnp.asarray(threshold, jnp.float32))  # fmt: skip
            meter.exclude(time.perf_counter() - t_eval)
        bar.update(step, **shown)
        if step % config.checkpoint_every_steps == 0 or step == last:
            manager.save(step, args=save_args(state))
    jax.block_until_ready(state)
    result = dict(steps=step, members=[], samples_per_second=meter.value(step))
    bar.close()
    manager.wait_until_finished()
    if int(state.step) < config.max_steps:  # stopped early: no best checkpoint to test yet
        return result

    tests = evaluate_members(forward, state, config, dataset, "test", members, axes, mesh, True)
    for k, (member, r) in enumerate(zip(members, tests, strict=True)):
        r = to_jsonable(dict(r, **member, test_occlusion_limit=config.test_occlusion_limit,
                        test_truncation_limit=config.test_truncation_limit,
                        best_step=int(state.best_step[k]),
                        val_neutral_f1=float(state.best_metric[k])))  # fmt: skip
        result["members"].append(r)
    if _is_writer():
        _write_test_metrics(os.path.join(workdir, "eval"), result["members"])
    if num == 1:
        result.update(result["members"][0])
    return result
