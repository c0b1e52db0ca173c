"""Statistics of the sweeps: bootstrap intervals over test images, Tukey's HSD groups with
compact letters (the ranks of Table 3 are `sweep_rows.significance_ranks`).

The paper reports 95% bootstrap intervals (its figures' vertical bars), the best-performing
group of train settings per test setting by Tukey's HSD (Table 2) and significance letters and
average ranks (Table 3). Tukey's HSD here is one all-pairs test (scipy.stats.tukey_hsd), not
repeated two-group ANOVAs as in the authors' scripts, and its observations are independent:
the scores of disjoint folds of the test images (`fold_indices`, `fold_statistics`), not
bootstrap replicates, whose spread is already a standard error (HSD would divide it by the
square root of their number again, so that any difference turned significant with enough
resamples).
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import scipy.stats


def resample_indices(n: int, n_resamples: int, seed: int) -> np.ndarray:
    """[n_resamples, n] indices drawn with replacement. The same (n, n_resamples, seed) gives
    the same indices, so statistics of different models on the same images are paired."""
    if n_resamples < 100:
        raise ValueError(f"bootstrap: n_resamples={n_resamples}, need at least 100")
    if n < 1:
        raise ValueError("bootstrap: no samples to resample")
    return np.random.default_rng(seed).integers(0, n, size=(n_resamples, n))


def bootstrap(
    samples: Sequence | np.ndarray,
    statistic: Callable,
    n_resamples: int = 1000,
    seed: int = 0,
    units: Sequence | None = None,
) -> object:
    """Bootstrap replicates of `statistic` over `samples` resampled with replacement.

    samples: a sequence (e.g. per-image `freshnet_jax.metrics.ImageRecord`s) or an array whose
    first axis is resampled. statistic: resampled samples -> a number, an array, or a (nested)
    dict of those. units: optional [n] the unit of each sample (e.g. the photo of overlapping
    patches): the units are resampled, each drawn unit bringing all its samples (a cluster
    bootstrap), since samples of one unit are not independent. Returns the same structure with
    each leaf stacked to [n_resamples, ...] (non-numeric leaves are dropped).
    """
    if units is None:
        idx = resample_indices(len(samples), n_resamples, seed)
    else:
        if len(units) != len(samples):
            raise ValueError(f"bootstrap: {len(units)} units for {len(samples)} samples")
        num_units, unit_of = _unit_index(units)
        members = [np.flatnonzero(unit_of == u) for u in range(num_units)]
        drawn = resample_indices(len(members), n_resamples, seed)
        idx = [np.concatenate([members[u] for u in row]) for row in drawn]
    if isinstance(samples, np.ndarray):
        draws = [statistic(samples[i]) for i in idx]
    else:
        draws = [statistic([samples[j] for j in i]) for i in idx]
    return _stack(draws)


def fold_indices(units: Sequence, folds: int, seed: int) -> np.ndarray:
    """[n] fold of each of n samples: the distinct `units` (e.g. the photo or view an image
    comes from) shuffled by `seed` and dealt round-robin into min(folds, distinct units) folds,
    so that samples of one unit share a fold (one unit: one fold, too few for a test). Same
    (units, folds, seed), same folds."""
    if folds < 2:
        raise ValueError(f"fold_indices: folds={folds}, need at least 2")
    num_units, unit_of = _unit_index(units)
    if num_units < 1:
        raise ValueError("fold_indices: no samples")
    order = np.random.default_rng(seed).permutation(num_units)
    fold_of_unit = np.empty(num_units, np.int64)
    fold_of_unit[order] = np.arange(num_units) % min(folds, num_units)
    return fold_of_unit[unit_of]


def _unit_index(units: Sequence) -> tuple[int, np.ndarray]:
    """(U, [n] index in [0, U) of each sample's unit): the distinct units (compared as text)
    in sorted order."""
    names, unit_of = np.unique(np.asarray([str(u) for u in units]), return_inverse=True)
    return len(names), unit_of.reshape(-1)


def fold_statistics(samples: Sequence, fold: np.ndarray, statistic: Callable) -> object:
    """`statistic` of each fold's samples (fold: [n] from `fold_indices`), stacked like
    `bootstrap`'s replicates: each leaf [K, ...], K = the number of folds."""
    fold = np.asarray(fold)
    if len(fold) != len(samples):
        raise ValueError(f"fold_statistics: {len(fold)} folds for {len(samples)} samples")
    return _stack([statistic([samples[j] for j in np.flatnonzero(fold == k)])
                   for k in range(int(fold.max()) + 1)])  # fmt: skip


def _stack(draws: list):
    first = draws[0]
    if isinstance(first, Mapping):
        out = {k: _stack([d[k] for d in draws]) for k in first}
        return {k: v for k, v in out.items() if v is not None}
    if isinstance(first, numbers.Number | np.ndarray | np.generic):
        return np.asarray(draws, np.float64)
    return None


def percentile_interval(replicates, confidence: float = 0.95):
    """(low, high) percentile interval of replicates [R, ...] (NaN replicates ignored), or the
    same nested dict structure of (low, high) pairs. Scalars give floats, arrays [...]."""
    if isinstance(replicates, Mapping):
        return {k: percentile_interval(v, confidence) for k, v in replicates.items()}
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    r = np.asarray(replicates, np.float64)
    tail = 50.0 * (1.0 - confidence)
    with np.errstate(all="ignore"):
        finite = np.isfinite(r).any(axis=0)
        safe = np.where(finite, r, 0.0)  # all-NaN leaves give NaN below, without a warning
        low = np.where(finite, np.nanpercentile(safe, tail, axis=0), np.nan)
        high = np.where(finite, np.nanpercentile(safe, 100.0 - tail, axis=0), np.nan)
    if r.ndim == 1:
        return float(low), float(high)
    return low, high


def bootstrap_interval(
    samples: Sequence | np.ndarray,
    statistic: Callable,
    n_resamples: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
):
    """Percentile bootstrap interval of `statistic` (see `bootstrap`): (low, high), or a dict
    of them when the statistic returns a dict (e.g. `freshnet_jax.metrics.evaluate_records`)."""
    return percentile_interval(bootstrap(samples, statistic, n_resamples, seed), confidence)


@dataclasses.dataclass
class TukeyResult:
    """Tukey's HSD over G groups.

    Attributes:
      names: [G] group names, best mean first.
      means: [G] group means, in `names` order.
      pvalues: [G, G] adjusted p-values, in `names` order (1 on the diagonal).
      best_group: names whose mean is not significantly different from the best (the best
        included; the paper's Table 2).
      letters: {name: compact letters}; two groups share a letter iff they are not
        significantly different ('a' marks the best; the paper's Table 3).
    """

    names: list[str]
    means: np.ndarray
    pvalues: np.ndarray
    best_group: list[str]
    letters: dict[str, str]


def compact_letters(pvalues: np.ndarray, alpha: float = 0.05) -> list[str]:
    """Compact letter display by insert-and-absorb (Piepho 2004).

    pvalues: [G, G] symmetric, groups ordered best first. Returns [G] letter strings: groups i
    and j share a letter iff pvalues[i, j] >= alpha. Letters are assigned in order of the best
    group each letter holds, so the best group gets 'a'.
    """
    p = np.asarray(pvalues, np.float64)
    g = p.shape[0]
    if p.shape != (g, g):
        raise ValueError(f"compact_letters: p-values of shape {p.shape}, expected square")
    columns = [frozenset(range(g))]
    for i in range(g):
        for j in range(i + 1, g):
            if not p[i, j] < alpha:
                continue
            split = []
            for col in columns:  # insert: a column holding both is split in two
                split += [col - {i}, col - {j}] if i in col and j in col else [col]
            columns = [c for c in dict.fromkeys(split) if c and not any(c < o for o in split)]
    columns.sort(key=lambda c: sorted(c))
    if len(columns) > 26:
        raise ValueError(f"compact_letters: {len(columns)} letters needed, at most 26")
    letters = "abcdefghijklmnopqrstuvwxyz"
    return ["".join(letters[k] for k, c in enumerate(columns) if i in c) for i in range(g)]


def tukey_groups(
    samples: Mapping[str, np.ndarray], alpha: float = 0.05, higher_is_better: bool = True
) -> TukeyResult:
    """Tukey's HSD (scipy.stats.tukey_hsd) over {name: [n_i] samples}, G >= 2 groups.

    Returns the `TukeyResult` with groups sorted best mean first (highest when
    higher_is_better), the best-performing group and the compact letters."""
    names = list(samples)
    if len(names) < 2:
        raise ValueError(f"tukey_groups: need at least 2 groups, got {names}")
    arrays = [np.asarray(samples[n], np.float64).reshape(-1) for n in names]
    for n, a in zip(names, arrays, strict=True):
        if len(a) < 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"tukey_groups: group {n!r} needs >= 2 finite samples")
    means = np.array([a.mean() for a in arrays])
    order = np.argsort(-means if higher_is_better else means, kind="stable")
    pvalues = scipy.stats.tukey_hsd(*[arrays[k] for k in order]).pvalue
    pvalues = np.where(np.eye(len(order), dtype=bool), 1.0, pvalues)
    ordered = [names[k] for k in order]
    best = [n for n, pv in zip(ordered, pvalues[0], strict=True) if not pv < alpha]
    letters = dict(zip(ordered, compact_letters(pvalues, alpha), strict=True))
    return TukeyResult(ordered, means[order], pvalues, best, letters)
