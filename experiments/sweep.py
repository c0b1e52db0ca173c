"""Sweep members, vmapped training chunks and their evaluation, as cached stages.

A member is one model: (dataset role, train occlusion limit, seed). Members that read the same
dataset train together in chunks of up to `config.members_per_run` (one vmapped run,
freshnet_jax.train); `--config.sweep_index=k` runs member k alone (a cluster job), and
`--config.merge=True` then only collects the members' results. Every chunk is a stage
`train-KEY` (its key covers the training config, the members and the dataset's stage), followed
by a stage `eval-KEY` holding `rows.jsonl`: each member at every test limit, with bootstrap
intervals (`config.bootstrap.confidence`; the test images resampled by their photo or view,
`orchard.build.origin_unit`) and the F1 and neutral F1 of `config.tukey.folds` disjoint folds of
the test images (each photo or view whole; the same folds for every member), the observations
of the report's Tukey HSD.
"""

from __future__ import annotations

import json
import pathlib

import ml_collections
from absl import logging

from experiments import stages
from experiments.analysis.sweep_rows import read_jsonl
from experiments.stages import Stage
from gsplat_jax.progress import to_jsonable

FOLDED = ("f1", "neutral_f1")


def chunks(members: list[dict], size: int) -> list[list[dict]]:
    """Members grouped by dataset role, in order, at most `size` per group."""
    out = []
    for role in dict.fromkeys(m["role"] for m in members):
        group = [m for m in members if m["role"] == role]
        out += [group[i : i + size] for i in range(0, len(group), max(1, size))]
    return out


def select(members: list[dict], config) -> list[list[dict]]:
    """The chunks this process runs: all (default), or member `config.sweep_index` alone."""
    if config.sweep_index >= 0:
        if config.sweep_index >= len(members):
            raise ValueError(f"sweep_index={config.sweep_index}: the sweep has {len(members)}")
        return [[members[config.sweep_index]]]
    if config.merge:
        return [[m] for m in members]
    return chunks(members, int(config.members_per_run))


def train_config(config, dataset_path, chunk: list[dict]):
    """The freshnet training config of one chunk."""
    cfg = ml_collections.ConfigDict(config.train.to_dict())
    cfg.dataset = str(dataset_path)
    cfg.test_occlusion_limit = float(config.report_test_limit)
    cfg.sweep.members = [
        dict(train_occlusion_limit=float(m["train_limit"]), seed=int(m["seed"])) for m in chunk
    ]
    cfg.sweep_index = -1
    return cfg


def train_stage(workdir, config, chunk, dataset_path, parent: Stage) -> Stage:
    from freshnet_jax.train import train_and_evaluate

    cfg = train_config(config, dataset_path, chunk)
    key = _train_key(config, chunk, dataset_path, parent)

    def build(out: pathlib.Path):
        result = train_and_evaluate(cfg, str(out))
        return dict(steps=result["steps"], samples_per_second=result["samples_per_second"])

    return stages.run_stage(workdir, "train", key, build, (parent,))


def member_thresholds(train_dir: pathlib.Path, num: int) -> list[float]:
    """The score threshold each member's best checkpoint chose on validation (written by
    freshnet_jax.train into eval/[member_k/]test_metrics.json)."""
    if num == 1:
        paths = [train_dir / "eval" / "test_metrics.json"]
    else:
        paths = [train_dir / "eval" / f"member_{k}" / "test_metrics.json" for k in range(num)]
    out = []
    for p in paths:
        doc = json.loads(p.read_text())
        if "score_threshold" not in doc:
            raise ValueError(f"{p}: no score_threshold (not written by freshnet_jax.train)")
        out.append(float(doc["score_threshold"]))
    return out


def evaluate_member(pairs, units, train_set, member, config, threshold: float) -> list[dict]:
    """One model's rows at every test limit (detections scoring >= threshold): metrics,
    bootstrap intervals and fold scores; the constant-axis baseline from `train_set`.
    units: [images] the photo or view of each test image (`orchard.build.origin_unit`): the
    bootstrap resamples them (a cluster bootstrap) and the folds keep each one whole."""
    from experiments.analysis import stats
    from freshnet_jax import metrics
    from freshnet_jax.train import constant_axis

    ious = metrics.pairwise_ious(pairs)
    axis = constant_axis(train_set, float(member["train_limit"]))
    boot = config.bootstrap
    # The ground truth of the training run's validation and test_metrics.json.
    truncation = float(config.train.test_truncation_limit)
    fold = stats.fold_indices(units, int(config.tukey.folds), int(config.tukey.seed))
    rows = []
    for limit in config.test_limits:
        records = metrics.image_records(pairs, float(limit), ious=ious, truncation_limit=truncation)

        def statistic(rs, axis=axis):
            return metrics.evaluate_records(rs, score_threshold=threshold, constant_axis=axis)

        values = statistic(records)
        reps = stats.bootstrap(records, statistic, int(boot.n_resamples), int(boot.seed), units)
        intervals = stats.percentile_interval(
            {k: v for k, v in reps.items() if k != "per_bin"}, float(boot.confidence)
        )
        folds = stats.fold_statistics(records, fold, statistic)
        row = dict(
            source=member["source"], role=member["role"], train_limit=member["train_limit"],
            seed=member["seed"], test_limit=float(limit),
            metrics={k: v for k, v in values.items() if k != "per_bin"},
            intervals=intervals, folds={k: folds[k] for k in FOLDED},
            per_bin=values["per_bin"],
        )  # fmt: skip
        if config.get("record_axes", False):
            # The matched fruits' predicted and true axes (orientation distributions).
            row["predicted_axes"], row["true_axes"] = metrics.matched_axes(
                records, score_threshold=threshold
            )
        rows.append(row)
    return rows


def eval_stage(workdir, config, chunk, dataset_path, train: Stage, test_path=None) -> Stage:
    """rows.jsonl of a trained chunk on the test split of `test_path` (default: of the
    dataset it trained on)."""
    from freshnet_jax import train as train_lib
    from freshnet_jax.train_state import restore_best_variables
    from orchard.build import origin_unit
    from orchard.dataset import read_dataset

    test_path = dataset_path if test_path is None else test_path
    key = dict(test_limits=list(config.test_limits), bootstrap=config.bootstrap.to_dict(),
               tukey=config.tukey.to_dict(), resample="photo", test=str(test_path),
               axes=bool(config.get("record_axes", False)))  # fmt: skip

    def build(out: pathlib.Path):
        dataset, train_set = read_dataset(test_path), read_dataset(dataset_path)
        cfg = train_config(config, dataset_path, chunk)
        variables = restore_best_variables(str(train.path))
        thresholds = member_thresholds(train.path, len(chunk))
        rows = []
        # The photo or view of each test image, in predict's order: the resampling and fold unit.
        units = [origin_unit(s.origin) or s.id for s in dataset.split("test")]
        for member, var, t in zip(chunk, variables, thresholds, strict=True):
            pairs = train_lib.predict(var, cfg, dataset, "test")
            rows += evaluate_member(pairs, units, train_set, member, config, t)
        text = "".join(json.dumps(to_jsonable(r)) + "\n" for r in rows)
        (out / "rows.jsonl").write_text(text)
        return dict(rows=len(rows))

    return stages.run_stage(workdir, "eval", key, build, (train,))


def run_members(workdir, config, members: list[dict], datasets: dict) -> list | None:
    """Trains and evaluates this process's chunks; returns all rows when every member of the
    sweep has finished (else None: another process still has some).

    datasets: {role: (dataset path, the stage that made it[, test dataset path])}.
    """
    todo = select(members, config)
    rows, missing = [], 0
    for chunk in todo:
        path, parent, *test = datasets[chunk[0]["role"]]
        if config.merge:
            t_key = stages.stage_key("train", _train_key(config, chunk, path, parent), (parent,))
            t_path = pathlib.Path(workdir) / f"train-{t_key}"
            if not stages.is_finished(t_path):
                missing += 1
                continue
            train = Stage("train", t_key, t_path.absolute())
        else:
            train = train_stage(workdir, config, chunk, path, parent)
        ev = eval_stage(workdir, config, chunk, path, train, *test)
        rows += read_jsonl(ev.path / "rows.jsonl")
    if missing:
        logging.error("merge: %d of %d members have not finished training", missing, len(todo))
        return None
    if config.sweep_index >= 0:
        logging.info("member %d done; run with --config.merge=True to report", config.sweep_index)
        return None
    return rows


def _train_key(config, chunk, dataset_path, parent: Stage) -> dict:
    """The stage key config of a chunk: the dataset enters through its stage's key."""
    key = train_config(config, dataset_path, chunk).to_dict()
    key["dataset"] = str(pathlib.Path(dataset_path).relative_to(parent.path))
    return key
