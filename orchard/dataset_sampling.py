"""Training sets of the dataset-size experiment, sized by normalised label count.

Paper, section "Dataset size experiment": "the dataset sizes were equalized using the number of
instances in the dataset relative to the number of instances in the dataset containing the
original images". A normalised label count f means f x N_ref labels in the train split, N_ref the
label count of the ORIGINAL train split at the same occlusion limit (15,419 at <= 95 % in the
paper). Original-only and rendered-only sets (f = 0.125 ... 1.0) are random subsets of the
complete train split (`subsample`). Mixed sets (`mix`): "Using mixed images, the model was trained
with datasets containing 25%, 50%, 100%, and 200% of the number of instances. At these sizes,
both sources accounted for half the training instances. At 200%, all original images were used.
The dataset was further expanded using only rendered images, resulting in datasets containing
300%, 400%, and 500% of the number of instances."

Samples are drawn in a seeded random order until the train label count reaches the target (it
overshoots by less than one image's labels); with one seed, a smaller set is a prefix of a larger
one. Labels are counted at `max_occlusion` but stored whole (the limit is applied on reading, as
for every dataset). Val and test splits are kept whole. Files are hard-linked or copied through
`DatasetWriter.add_from`, never re-encoded; dataset.json "provenance" records what was done.
"""

from __future__ import annotations

import numpy as np

from orchard.dataset import Dataset, DatasetWriter, Sample, read_dataset

TRAIN = "train"


def _open(dataset) -> Dataset:
    return dataset if isinstance(dataset, Dataset) else read_dataset(dataset)


def _count(dataset: Dataset, sample: Sample, max_occlusion) -> int:
    limit = np.inf if max_occlusion is None else max_occlusion
    return int(np.count_nonzero(dataset.occlusion(sample) <= limit))


def _draw(dataset: Dataset, target: float, rng, max_occlusion) -> tuple[list[Sample], int]:
    """Train samples in a seeded random order until their label count (occlusion <=
    max_occlusion) reaches `target`; returns them in file order, and their label count."""
    train = dataset.split(TRAIN)
    chosen, count = [], 0
    for i in rng.permutation(len(train)):
        if count >= target:
            break
        chosen.append(int(i))
        count += _count(dataset, train[i], max_occlusion)
    if count < target:
        limit = "" if max_occlusion is None else f" at occlusion <= {max_occlusion}"
        raise ValueError(
            f"{dataset.path}: the train split has {count} labels{limit}, fewer than the "
            f"{target:g} asked for"
        )
    return [train[i] for i in sorted(chosen)], count


def _parent(role: str, dataset: Dataset) -> dict:
    return dict(role=role, path=str(dataset.path), name=dataset.info["name"])


def _check_fraction(fraction: float, reference_labels: int) -> None:
    if not fraction > 0 or not reference_labels > 0:
        raise ValueError(
            f"fraction ({fraction}) and reference_labels ({reference_labels}) must be positive"
        )


def subsample(
    dataset,
    out_path,
    fraction: float,
    reference_labels: int | None = None,
    seed: int = 0,
    max_occlusion: float | None = None,
    name: str | None = None,
    eval_dataset=None,
) -> Dataset:
    """Writes a copy of `dataset` whose train split is a seeded random subset holding
    `fraction * reference_labels` labels (occlusion <= max_occlusion); val/test whole, or taken
    from `eval_dataset`.

    Args:
      dataset: a `Dataset` or its folder.
      out_path: the new dataset folder.
      fraction: the normalised label count f > 0.
      reference_labels: N_ref, the ORIGINAL train split's label count at `max_occlusion`;
        None: this dataset's own (right when `dataset` is the original one).
      seed: the draw order's seed. max_occlusion: the limit labels are counted at (None: all).
      name: the new dataset's name (default: parent name + "-x{fraction}").
      eval_dataset: optional `Dataset` (or folder) split by the same trees whose val/test
        splits replace this one's, e.g. the original photos for a rendered subset, so that it
        picks its checkpoint and threshold on the domain it is tested on. The result is then
        'mixed' and its ids "<source>-ID" as in `mix`.
    Returns: the new dataset, read back.
    """
    dataset = _open(dataset)
    if reference_labels is None:
        reference_labels = dataset.num_labels(TRAIN, max_occlusion)
    _check_fraction(fraction, reference_labels)
    target = fraction * reference_labels
    chosen, count = _draw(dataset, target, np.random.default_rng(seed), max_occlusion)
    keep = {s.id for s in chosen}
    provenance = dict(
        operation="subsample",
        fraction=fraction,
        reference_labels=int(reference_labels),
        target_labels=target,
        max_occlusion=max_occlusion,
        seed=seed,
        parents=[_parent(dataset.info["source"], dataset)],
        train=dict(images=len(chosen), labels=count, normalised=count / reference_labels),
    )
    name = name or f"{dataset.info['name']}-x{fraction:g}"
    info = dataset.info
    if eval_dataset is None:  # (parent, id prefix, samples) in the order they are written
        source, config, trees = info["source"], info.get("config"), info["trees"]
        parts = [(dataset, "", [s for s in dataset.samples if s.split != TRAIN or s.id in keep])]
    else:
        evaluation = _open(eval_dataset)
        trees = _merged_trees(evaluation, dataset)
        train_role, eval_role = info["source"], evaluation.info["source"]
        provenance.update(eval_source=eval_role)
        provenance["parents"].append(_parent(eval_role, evaluation))
        source, held_out = "mixed", [s for s in evaluation.samples if s.split != TRAIN]
        config = {
            train_role: info.get("config"),
            f"eval_{eval_role}": evaluation.info.get("config"),
        }
        parts = [(dataset, f"{train_role}-", chosen), (evaluation, f"{eval_role}-", held_out)]
    with DatasetWriter(out_path, name, source, config, trees, provenance) as writer:
        for parent, prefix, samples in parts:
            for s in samples:
                writer.add_from(parent, s, prefix + s.id)
    return read_dataset(out_path)


def _merged_trees(original: Dataset, rendered: Dataset) -> dict:
    """{split: tree ids} of both parents; a tree in different splits is an error (leakage)."""
    where = {}
    for d in (original, rendered):
        for split, ids in d.info["trees"].items():
            for t in ids:
                if where.setdefault(int(t), split) != split:
                    raise ValueError(
                        f"tree {t} is in split {where[int(t)]!r} of one parent and {split!r} of "
                        f"the other ({original.path}, {rendered.path})"
                    )
    splits = list(original.info["splits"])
    splits += [s for s in rendered.info["splits"] if s not in splits]
    return {s: sorted(t for t, ts in where.items() if ts == s) for s in splits}


def mix(
    original,
    rendered,
    out_path,
    fraction: float,
    reference_labels: int | None = None,
    seed: int = 0,
    max_occlusion: float | None = None,
    eval_source: str = "original",
    name: str | None = None,
) -> Dataset:
    """Writes a mixed dataset whose train split holds `fraction * reference_labels` labels
    (occlusion <= max_occlusion), half original and half rendered; where half the target exceeds
    the original train split, all of it and rendered images for the rest (paper: 2.0 uses all
    original images, 3.0 to 5.0 add only rendered ones).

    The original half is drawn exactly as `subsample(original, fraction / 2, ..., seed)` draws;
    the rendered part fills up to the total (so both halves agree within one image's labels).
    Sample ids become "original-ID" and "rendered-ID" (the parents' ids may collide).

    Args:
      original, rendered: `Dataset`s or folders, split by the same trees.
      fraction: the normalised label count f > 0.
      reference_labels: N_ref (None: the original train split's count at `max_occlusion`).
      eval_source: where the non-train splits come from: 'original' (the paper evaluates on the
        original test set), 'rendered' or 'both'.
    Returns: the new dataset, read back.
    """
    original, rendered = _open(original), _open(rendered)
    trees = _merged_trees(original, rendered)
    if eval_source not in ("original", "rendered", "both"):
        raise ValueError(f"eval_source must be 'original', 'rendered' or 'both': {eval_source!r}")
    available = original.num_labels(TRAIN, max_occlusion)
    if reference_labels is None:
        reference_labels = available
    _check_fraction(fraction, reference_labels)
    target = fraction * reference_labels
    if target / 2 >= available:
        from_original, n_original = original.split(TRAIN), available
    else:
        from_original, n_original = _draw(
            original, target / 2, np.random.default_rng(seed), max_occlusion
        )
    from_rendered, n_rendered = [], 0
    if target > n_original:
        from_rendered, n_rendered = _draw(
            rendered, target - n_original, np.random.default_rng([seed, 1]), max_occlusion
        )
    train = dict(
        original=dict(images=len(from_original), labels=n_original),
        rendered=dict(images=len(from_rendered), labels=n_rendered),
        labels=n_original + n_rendered,
        normalised=(n_original + n_rendered) / reference_labels,
    )
    provenance = dict(
        operation="mix",
        fraction=fraction,
        reference_labels=int(reference_labels),
        target_labels=target,
        max_occlusion=max_occlusion,
        seed=seed,
        eval_source=eval_source,
        parents=[_parent("original", original), _parent("rendered", rendered)],
        train=train,
    )
    config = dict(original=original.info.get("config"), rendered=rendered.info.get("config"))
    name = name or f"mixed-x{fraction:g}"
    with DatasetWriter(out_path, name, "mixed", config, trees, provenance) as writer:
        for role, parent, chosen in (
            ("original", original, from_original),
            ("rendered", rendered, from_rendered),
        ):
            for s in chosen:
                writer.add_from(parent, s, f"{role}-{s.id}")
            if eval_source in (role, "both"):
                for s in parent.samples:
                    if s.split != TRAIN:
                        writer.add_from(parent, s, f"{role}-{s.id}")
    return read_dataset(out_path)
