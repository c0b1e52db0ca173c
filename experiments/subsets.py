"""The training sets of the dataset-size sweep: label-count subsets of the original and
rendered datasets and their mixes (orchard.dataset_sampling), one cached stage each."""

from __future__ import annotations

import json
import pathlib

from absl import logging

from experiments import stages
from experiments.stages import Stage

KINDS = ("original", "rendered", "mixed")


def role_name(kind: str, fraction: float, seed: int) -> str:
    return f"{kind}@{float(fraction):g}#{int(seed)}"


def feasible_fraction(kind: str, fraction: float, original: int, rendered: int, reference: int):
    """`fraction`, or the largest normalised label count the parents can give when they hold
    fewer labels (orchard.dataset_sampling.mix: half original up to 2.0, all of it beyond,
    the rest rendered). original, rendered: their train labels; reference: the normalising
    count. A small margin keeps sample-granular draws inside what exists."""
    ref = max(int(reference), 1)
    if kind == "original":
        most = original / ref
    elif kind == "rendered":
        most = rendered / ref
    else:
        most = (original + rendered) / ref if rendered > original else 2.0 * rendered / ref
    return min(float(fraction), 0.98 * most)


def subset_stage(workdir, config, kind, fraction, seed, prepared, reference: int) -> Stage:
    """A stage holding `dataset/`: `fraction` x `reference` train labels of `kind`."""
    from orchard.dataset import read_dataset
    from orchard.dataset_sampling import mix, subsample

    limit = float(config.train_limit)
    key = dict(kind=kind, fraction=float(fraction), seed=int(seed), limit=limit, val="original")
    original_path, datasets = prepared["original"]
    rendered_path, _ = prepared["rendered_full"]

    def build(out: pathlib.Path):
        original, rendered = read_dataset(original_path), read_dataset(rendered_path)
        f = feasible_fraction(kind, float(fraction), original.num_labels("train", limit),
                              rendered.num_labels("train", limit), reference)  # fmt: skip
        if f < float(fraction):
            logging.warning("subset %s x%g: only x%.3f of the reference labels exist; using it",
                            kind, fraction, f)  # fmt: skip
        if kind == "mixed":
            mix(original, rendered, out / "dataset", f, reference_labels=reference,
                seed=int(seed), max_occlusion=limit)  # fmt: skip
        else:
            # Every kind picks its checkpoint and threshold on the original val photos, the
            # domain all of them are tested on (as `mix` does by default).
            subsample(original if kind == "original" else rendered, out / "dataset", f,
                      reference_labels=reference, seed=int(seed), max_occlusion=limit,
                      eval_dataset=None if kind == "original" else original)  # fmt: skip
        labels = read_dataset(out / "dataset").num_labels("train", limit)
        return dict(train_labels=labels, fraction=f)

    return stages.run_stage(workdir, "subset", key, build, (datasets,))


def size_roles(workdir, config, prepared) -> tuple[dict, list[dict], int]:
    """({role: (train dataset, stage, original test dataset)}, members, reference labels).

    Each kind's fractions are first capped to what its parents hold (`feasible_fraction`);
    fractions that cap to the same value make one subset, not several identical ones that the
    report would average as if they were seeds."""
    from orchard.dataset import read_dataset

    original_path, _ = prepared["original"]
    limit = float(config.train_limit)
    original = read_dataset(original_path).num_labels("train", limit)
    rendered = read_dataset(prepared["rendered_full"][0]).num_labels("train", limit)
    reference = original
    roles, members = {}, []
    for kind in KINDS:
        capped: dict[float, list[float]] = {}
        for fraction in config.fractions[kind]:
            f = feasible_fraction(kind, float(fraction), original, rendered, reference)
            capped.setdefault(f, []).append(float(fraction))
        for f, asked in capped.items():
            if asked != [f]:
                logging.warning("subset %s: fractions %s cap to x%.3f (all the labels there "
                                "are): one subset", kind, asked, f)  # fmt: skip
            for seed in config.seeds:
                stage = subset_stage(workdir, config, kind, f, seed, prepared, reference)
                name = role_name(kind, f, seed)
                roles[name] = (stage.path / "dataset", stage, original_path)
                members.append(dict(source=kind, role=name, train_limit=float(config.train_limit),
                                    seed=int(seed)))  # fmt: skip
    return roles, members, reference


def size_row(row: dict, roles: dict) -> dict:
    """An evaluation row (experiments.sweep) as a dataset-size report row."""
    kind, rest = row["role"].split("@")
    _, stage, _ = roles[row["role"]]
    summary = stage.info.get("summary", {})
    if "train_labels" not in summary:
        raise ValueError(f"{stage.path / stages.MARKER}: no summary.train_labels (not a subset)")
    return dict(
        kind=kind,
        fraction=float(summary.get("fraction", rest.split("#")[0])),
        train_labels=int(summary["train_labels"]),
        seed=row["seed"],
        metrics=row["metrics"],
        intervals=row["intervals"],
        predicted_axes=row["predicted_axes"],
        true_axes=row["true_axes"],
    )


def effort(prepared) -> dict:
    """manual_annotations and labels_produced (all train labels of both sources), for the
    annotation-effort table (paper Table 4)."""
    datasets = prepared["datasets"]
    path = datasets.path / "build.json"
    build = json.loads(path.read_text())
    try:
        produced = sum(int(build[s]["labels"]) for s in ("original", "rendered") if s in build)
        return dict(manual_annotations=int(build["num_annotations"]), labels_produced=produced)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: not an orchard.build summary ({type(e).__name__} {e})") from e
