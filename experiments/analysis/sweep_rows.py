r"""Result rows of the two sweeps: their format, validation and seed-averaged tables.

The sweep binaries hand `experiments.analysis.report` a list of JSON-able dicts (or the
dataclasses below); `OcclusionRow.from_dict` / `DatasetSizeRow.from_dict` check them.

Occlusion-sweep row, one per (source, train_limit, seed, test_limit):
  source: 'original' | 'rendered'; train_limit, test_limit: occlusion limits as fractions in
  (0, 1] (0.95 is shown as <=95%); seed: int;
  metrics: {name: float | None} with every name in METRIC_NAMES (None or NaN where undefined;
    num_labels is the number of test labels evaluated);
    extra keys are ignored, so `freshnet_jax.metrics.evaluate(...)` can be passed as it is);
  intervals: {name: [low, high]} 95% bootstrap intervals over test images (f1 and neutral_f1
    required, others optional; nested dicts such as 'per_bin' are read only as below, so
    `stats.percentile_interval(replicates)` can be passed as it is);
  folds: {'neutral_f1': [K], 'f1': [K]} the scores of K disjoint folds of the test images
    (`stats.fold_indices`; NaN for a fold without labels). The folds are the same for every
    train limit (and seed) of a source at one test limit, and K is the same for all its rows;
  per_bin (optional; else metrics['per_bin']): {'edges': [B+1] occlusion fractions,
    'num_labels': [B], 'recall': [B], 'position_error_mm': [B], 'angle_error_deg': [B]}, with
    optional bin intervals {metric: [low [B], high [B]]} in per_bin['intervals'] or else in
    intervals['per_bin'].
Dataset-size row, one per (kind, fraction, seed):
  kind: 'original' | 'rendered' | 'mixed'; fraction: training label count normalised by the
  original training set's; train_labels: int (labels in this training set); seed: int;
  metrics and intervals as above;
  predicted_axes, true_axes: [M][3] unit fruit axes of the matched test fruits (same frame).

Seeds: every CSV has one row per setting with the metrics and interval bounds averaged over seeds
(`num_seeds` says how many). The samples handed to Tukey's HSD are the K fold scores, each
averaged over the seeds: the folds are disjoint sets of test images, the independent units
(the seeds score the same images, so the spread between seeds does not enter the test).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np

from experiments.analysis import stats

METRIC_NAMES = (
    "f1",
    "neutral_f1",
    "precision",
    "recall",
    "position_error_mm",
    "angle_error_deg",
    "angle_error_median_deg",
    "pitch_error_deg",
    "yaw_error_deg",
    "zero_axis_angle_error_deg",
    "constant_axis_angle_error_deg",
    "angle_error_calyx_visible_median_deg",
    "num_labels",
)
SOURCES = ("original", "rendered")
KINDS = ("original", "rendered", "mixed")
BIN_METRICS = ("recall", "position_error_mm", "angle_error_deg")


def pct(limit: float) -> str:
    """0.95 -> '95', 0.999 -> '99.9', 1.0 -> '100'."""
    return f"{100.0 * limit:.4g}"


def _float(v) -> float:
    return math.nan if v is None else float(v)


def _metrics(d: Mapping, where: str) -> dict[str, float]:
    missing = [m for m in METRIC_NAMES if m not in d]
    if missing:
        raise ValueError(f"{where}: metrics lack {missing}")
    return {m: _float(d[m]) for m in METRIC_NAMES}


def _intervals(d: Mapping, where: str) -> dict[str, tuple[float, float]]:
    for m in ("f1", "neutral_f1"):
        if m not in d:
            raise ValueError(f"{where}: intervals lack {m!r}")
    out = {}
    for m, v in d.items():
        if isinstance(v, Mapping):
            continue
        if len(v) != 2:
            raise ValueError(f"{where}: interval of {m!r} is not [low, high]: {v}")
        out[m] = (_float(v[0]), _float(v[1]))
    return out


def _per_bin(d: Mapping, where: str) -> dict | None:
    """The row's per_bin (module docstring) as arrays, with 'intervals' {metric: [2, B]}."""
    raw = d.get("per_bin") or d["metrics"].get("per_bin")
    if raw is None:
        return None
    out = {"edges": np.asarray(raw["edges"], np.float64)}
    nb = len(out["edges"]) - 1
    for m in ("num_labels", *BIN_METRICS):
        out[m] = np.asarray(raw.get(m, ()), np.float64).reshape(-1)
        if len(out[m]) != nb:
            raise ValueError(f"{where}: per_bin[{m!r}] needs {nb} values (edges - 1)")
    ivs = raw.get("intervals") or d.get("intervals", {}).get("per_bin") or {}
    out["intervals"] = {}
    for m in BIN_METRICS:
        if m in ivs:
            out["intervals"][m] = np.asarray(ivs[m], np.float64)
            if out["intervals"][m].shape != (2, nb):
                raise ValueError(f"{where}: per_bin interval of {m!r} is not [low [B], high [B]]")
    return out


def _limit(v, where: str) -> float:
    v = float(v)
    if not 0.0 < v <= 1.0:
        raise ValueError(f"{where}: occlusion limit {v} is not a fraction in (0, 1]")
    return v


@dataclasses.dataclass(frozen=True)
class OcclusionRow:
    """One model (source, train_limit, seed) evaluated at one test_limit (module docstring)."""

    source: str
    train_limit: float
    seed: int
    test_limit: float
    metrics: dict[str, float]
    intervals: dict[str, tuple[float, float]]
    folds: dict[str, np.ndarray]  # name -> [K]
    per_bin: dict | None = None  # see _per_bin

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "occlusion row") -> OcclusionRow:
        if isinstance(d, cls):
            return d
        if d.get("source") not in SOURCES:
            raise ValueError(f"{where}: source must be one of {SOURCES}, got {d.get('source')!r}")
        where = f"{where} ({d['source']}, train {d.get('train_limit')}, seed {d.get('seed')})"
        if "folds" not in d:
            raise ValueError(f"{where}: no 'folds' (rows written before 2026-12-25 carry "
                             "bootstrap replicates instead; evaluate the sweep again)")  # fmt: skip
        folds = {k: np.asarray(v, np.float64) for k, v in d["folds"].items()}
        if "neutral_f1" not in folds or folds["neutral_f1"].ndim != 1:
            raise ValueError(f"{where}: folds need a 1D 'neutral_f1' list")
        return cls(
            source=d["source"],
            train_limit=_limit(d["train_limit"], where),
            seed=int(d["seed"]),
            test_limit=_limit(d["test_limit"], where),
            metrics=_metrics(d["metrics"], where),
            intervals=_intervals(d["intervals"], where),
            folds=folds,
            per_bin=_per_bin(d, where),
        )


@dataclasses.dataclass(frozen=True)
class DatasetSizeRow:
    """One model (kind, fraction, seed) evaluated on the original test images."""

    kind: str
    fraction: float
    train_labels: int
    seed: int
    metrics: dict[str, float]
    intervals: dict[str, tuple[float, float]]
    predicted_axes: np.ndarray  # [M, 3]
    true_axes: np.ndarray  # [M, 3]

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "dataset-size row") -> DatasetSizeRow:
        if isinstance(d, cls):
            return d
        if d.get("kind") not in KINDS:
            raise ValueError(f"{where}: kind must be one of {KINDS}, got {d.get('kind')!r}")
        where = f"{where} ({d['kind']}, fraction {d.get('fraction')}, seed {d.get('seed')})"
        pred = np.asarray(d["predicted_axes"], np.float64).reshape(-1, 3)
        true = np.asarray(d["true_axes"], np.float64).reshape(-1, 3)
        if pred.shape != true.shape:
            raise ValueError(f"{where}: {len(pred)} predicted axes but {len(true)} true axes")
        if float(d["fraction"]) <= 0:
            raise ValueError(f"{where}: fraction must be positive")
        return cls(
            kind=d["kind"],
            fraction=float(d["fraction"]),
            train_labels=int(d["train_labels"]),
            seed=int(d["seed"]),
            metrics=_metrics(d["metrics"], where),
            intervals=_intervals(d["intervals"], where),
            predicted_axes=pred,
            true_axes=true,
        )


def read_jsonl(path) -> list[dict]:
    """Rows saved one JSON object per line (the sweeps' eval stages' rows.jsonl)."""
    path = pathlib.Path(path)
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i + 1}: not JSON: {e}") from e
    return rows


def seed_average(rows: Sequence, setting: dict) -> dict:
    """CSV row: `setting`, num_seeds, seed-mean metrics and seed-mean interval bounds."""
    out = dict(setting, num_seeds=len(rows))
    for m in METRIC_NAMES:
        out[m] = float(np.mean([r.metrics[m] for r in rows]))
        if all(m in r.intervals for r in rows):
            out[f"{m}_low"] = float(np.mean([r.intervals[m][0] for r in rows]))
            out[f"{m}_high"] = float(np.mean([r.intervals[m][1] for r in rows]))
    return out


def group_by(rows: Sequence, *fields: str) -> dict[tuple, list]:
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault(tuple(getattr(r, f) for f in fields), []).append(r)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in sorted(groups.items())}


def occlusion_table(rows: Sequence[OcclusionRow]) -> list[dict]:
    """occlusion_sweep.csv rows: one per (source, train_limit, test_limit), seeds averaged;
    sorted by source, then train and test limit from the highest."""
    groups = group_by(rows, "source", "train_limit", "test_limit")
    return [
        seed_average(groups[(s, tr, te)], dict(source=s, train_limit=tr, test_limit=te))
        for s, tr, te in sorted(groups, key=lambda k: (k[0], -k[1], -k[2]))
    ]


def fold_samples(rows: Sequence[OcclusionRow], metric: str = "neutral_f1") -> dict:
    """(source, train_limit, test_limit) -> [K] fold scores, each the mean over the seeds (the
    seeds score the same folds' images, so their S x K scores are not independent)."""
    out = {}
    for key, g in group_by(rows, "source", "train_limit", "test_limit").items():
        if len({len(r.folds[metric]) for r in g}) != 1:
            raise ValueError(f"occlusion rows {key}: seeds have different fold counts")
        out[key] = np.mean([r.folds[metric] for r in g], axis=0)
    return out


def limit_grid(rows: Sequence[OcclusionRow], source: str) -> tuple[list[float], list[float]]:
    """Train limits (descending) and test limits (descending) of a source; checks completeness."""
    keys = {(r.train_limit, r.test_limit) for r in rows if r.source == source}
    trains = sorted({k[0] for k in keys}, reverse=True)
    tests = sorted({k[1] for k in keys}, reverse=True)
    if len(keys) != len(trains) * len(tests):
        raise ValueError(
            f"occlusion rows of {source!r}: not every train limit has every test limit"
        )
    return trains, tests


def significance_ranks(means: Sequence[float], pvalues: np.ndarray, alpha: float) -> np.ndarray:
    """Rank of each group: 1 + the number of groups with a higher mean that differ significantly
    (p < alpha). means: [G]; pvalues: [G, G] symmetric. Tied groups share a rank, as in the
    paper's section 3.1: "using Tukey's HSD test to assign the same rank if there are no
    significant differences between train settings". Returns [G] floats."""
    means = np.asarray(means, np.float64)
    better = (means[None, :] > means[:, None]) & (np.asarray(pvalues) < alpha)
    return 1.0 + better.sum(axis=1).astype(np.float64)


def occlusion_statistics(rows: Sequence[OcclusionRow], alpha: float = 0.05):
    """Table 2 and Table 3 of the paper from the neutral-F1 fold scores.

    Returns (best_rows, train_rows): best_groups.csv rows (per source and test limit, the train
    limits in the best-performing Tukey HSD group, best mean first) and train_performance.csv
    rows (per source and train limit: neutral F1 averaged over test limits, its Tukey letters on
    the fold scores of that average, the average significance rank over test limits
    (`significance_ranks`) and how many test limits have the train limit in the best group)."""
    samples = fold_samples(rows)
    point = {
        (r["source"], r["train_limit"], r["test_limit"]): r["neutral_f1"]
        for r in occlusion_table(rows)
    }
    best_rows, train_rows = [], []
    for source in sorted({r.source for r in rows}):
        trains, tests = limit_grid(rows, source)
        names = [pct(t) for t in trains]
        ranks = np.zeros((len(tests), len(trains)))
        in_best = np.zeros((len(tests), len(trains)), int)
        for j, te in enumerate(tests):
            group = {n: samples[(source, tr, te)] for n, tr in zip(names, trains, strict=True)}
            pvalues, best_group, _, means = _tukey(group, alpha)
            best = sorted(best_group, key=lambda n: -means[names.index(n)])
            in_best[j] = [n in best for n in names]
            ranks[j] = significance_ranks(means, pvalues, alpha)
            best_rows.append(
                dict(
                    source=source,
                    test_limit=te,
                    best_group=";".join(best),
                    best_train_limit=trains[names.index(best[0])],
                    best_neutral_f1=point[(source, trains[names.index(best[0])], te)],
                )
            )
        if len({len(samples[(source, tr, te)]) for tr in trains for te in tests}) != 1:
            raise ValueError(f"occlusion rows of {source!r}: fold counts differ")
        averaged = {
            n: np.mean([samples[(source, tr, te)] for te in tests], axis=0)
            for n, tr in zip(names, trains, strict=True)
        }
        letters = _tukey(averaged, alpha)[2]
        for i, (n, tr) in enumerate(zip(names, trains, strict=True)):
            train_rows.append(
                dict(
                    source=source,
                    train_limit=tr,
                    neutral_f1=float(np.mean([point[(source, tr, te)] for te in tests])),
                    letters=letters[n],
                    average_rank=float(ranks[:, i].mean()),
                    best_group_count=int(in_best[:, i].sum()),
                    num_test_limits=len(tests),
                )
            )
    return best_rows, train_rows


def _tukey(samples: dict[str, np.ndarray], alpha: float):
    """stats.tukey_groups on {name: [N] samples} -> (p-values [G, G] in the order of `samples`,
    names in the best-performing group, {name: compact letters}, [G] the means the test
    compared, in the order of `samples`)."""
    arrays = {n: np.asarray(v, np.float64).reshape(-1) for n, v in samples.items()}
    if len({len(v) for v in arrays.values()}) == 1:
        # Paired folds: a fold with no test labels is NaN for every member; drop such folds
        # from all members alike, keeping the pairing (and the means on the same folds).
        keep = np.all(np.isfinite(np.stack(list(arrays.values()))), axis=0)
        arrays = {n: v[keep] for n, v in arrays.items()}
    if any(len(v) < 2 or not np.all(np.isfinite(v)) for v in arrays.values()) or len(arrays) < 2:
        # Too few finite folds to test (e.g. a test limit that leaves no labels): no
        # significant differences, every member in the best group.
        names = list(samples)
        pvalues = np.full((len(names), len(names)), np.nan)
        means = [float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")
                 for v in arrays.values()]  # fmt: skip
        return pvalues, names, {n: "a" for n in names}, means
    result = stats.tukey_groups(arrays, alpha=alpha)
    order = [list(result.names).index(n) for n in samples]
    pvalues = np.asarray(result.pvalues)[np.ix_(order, order)]
    means = [float(result.means[k]) for k in order]
    return pvalues, list(result.best_group), dict(result.letters), means


def bins_average(rows: Sequence[OcclusionRow]) -> dict:
    """Seed-averaged per_bin of rows with the same bins: edges [B+1], num_labels and each of
    BIN_METRICS [B], plus `<metric>_low` / `<metric>_high` [B] where every seed has intervals."""
    edges = np.asarray(rows[0].per_bin["edges"], np.float64)
    for r in rows:
        if not np.allclose(r.per_bin["edges"], edges):
            raise ValueError(f"occlusion rows {r.source}/{pct(r.train_limit)}: bin edges differ")
    out = dict(edges=edges)
    for m in ("num_labels", *BIN_METRICS):
        out[m] = np.mean([np.asarray(r.per_bin[m], np.float64) for r in rows], axis=0)
        ivs = [r.per_bin["intervals"].get(m) for r in rows]
        if m in BIN_METRICS and all(iv is not None for iv in ivs):
            out[f"{m}_low"], out[f"{m}_high"] = np.mean(ivs, axis=0)  # [2, B] -> [B], [B]
    return out


def dataset_size_table(rows: Sequence[DatasetSizeRow]) -> list[dict]:
    """dataset_size.csv rows: one per (kind, fraction), seeds averaged, kinds in KINDS order."""
    groups = group_by(rows, "kind", "fraction")
    keys = sorted(groups, key=lambda k: (KINDS.index(k[0]), k[1]))
    return [
        seed_average(
            groups[k],
            dict(
                kind=k[0], fraction=k[1], train_labels=np.mean([r.train_labels for r in groups[k]])
            ),
        )
        for k in keys
    ]
