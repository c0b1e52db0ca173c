"""Tests of experiments.analysis.stats: bootstrap against a closed form, Tukey's HSD against
scipy's documented example, compact letters, folds."""

import itertools

import numpy as np
import pytest

from experiments.analysis import stats

# scipy.stats.tukey_hsd's documented example.
SCIPY_GROUPS = {
    "group0": [24.5, 23.5, 26.4, 27.1, 29.9],
    "group1": [28.4, 34.2, 29.5, 32.2, 30.1],
    "group2": [26.1, 28.3, 24.3, 26.2, 27.8],
}


def test_bootstrap_mean_matches_normal_theory():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=2000)
    low, high = stats.bootstrap_interval(x, np.mean, n_resamples=2000, seed=1)
    half = 1.96 * x.std() / np.sqrt(len(x))
    assert low == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert high == pytest.approx(x.mean() + half, abs=0.1 * half)
    assert (low, high) == stats.bootstrap_interval(x, np.mean, n_resamples=2000, seed=1)
    assert (low, high) != stats.bootstrap_interval(x, np.mean, n_resamples=2000, seed=2)
    wide = stats.bootstrap_interval(x, np.mean, n_resamples=2000, seed=1, confidence=0.99)
    assert wide[0] < low and wide[1] > high
    with pytest.raises(ValueError, match="n_resamples"):
        stats.bootstrap_interval(x, np.mean, n_resamples=10)


def test_bootstrap_nested_dicts_arrays_and_sequences():
    values = [1.0, 2.0, 3.0, 4.0]

    def statistic(sample):
        a = np.asarray(sample)
        return {"mean": a.mean(), "inner": {"both": np.array([a.min(), np.nan])}, "name": "x"}

    reps = stats.bootstrap(values, statistic, n_resamples=200, seed=0)
    assert set(reps) == {"mean", "inner"}  # the string leaf is dropped
    assert reps["mean"].shape == (200,) and reps["inner"]["both"].shape == (200, 2)
    iv = stats.percentile_interval(reps)
    assert 1.0 <= iv["mean"][0] <= iv["mean"][1] <= 4.0
    low, high = iv["inner"]["both"]
    assert low[0] == 1.0 and np.isnan(low[1]) and np.isnan(high[1])
    # The same seed resamples the same images whatever the statistic (paired comparisons).
    np.testing.assert_array_equal(
        stats.resample_indices(4, 200, 0), stats.resample_indices(4, 200, 0)
    )


def test_bootstrap_of_metric_records_is_exact_on_identical_images():
    from freshnet_jax import metrics
    from tests.test_metrics import hand_image

    records = metrics.image_records([hand_image()] * 5, occlusion_limit=0.85)
    point = metrics.evaluate_records(records)
    iv = stats.bootstrap_interval(records, metrics.evaluate_records, n_resamples=100, seed=0)
    assert iv["f1"] == pytest.approx((point["f1"], point["f1"]))
    assert iv["neutral_f1"] == pytest.approx((0.5, 0.5))
    low, high = iv["per_bin"]["recall"]
    np.testing.assert_allclose(low, point["per_bin"]["recall"])
    assert np.isnan(high[1])


def test_cluster_bootstrap_draws_whole_units():
    """Three copies of one photo's score and one other photo: drawing photos, a replicate's
    mean is 1 (a, a), 2 (a and b) or 5 (b, b), never what drawing the four images would give."""
    samples, units = [1.0, 1.0, 1.0, 5.0], ["a", "a", "a", "b"]
    reps = stats.bootstrap(samples, np.mean, n_resamples=400, seed=0, units=units)
    assert set(np.round(reps, 9)) == {1.0, 2.0, 5.0}
    np.testing.assert_array_equal(reps, stats.bootstrap(samples, np.mean, 400, 0, units))
    plain = stats.bootstrap(samples, np.mean, n_resamples=400, seed=0)
    assert len(set(np.round(plain, 9))) > 3
    with pytest.raises(ValueError, match="3 units for 4 samples"):
        stats.bootstrap(samples, np.mean, 400, 0, units[:3])


def test_folds_keep_a_unit_together_and_deal_units_evenly():
    units = ["p0", "p0", "p1", "p2", "p2", "p2", "p3", "p4", "p5", "p6"]
    fold = stats.fold_indices(units, folds=3, seed=0)
    for u in set(units):  # every sample of a unit in one fold
        assert len({int(f) for f, v in zip(fold, units, strict=True) if v == u}) == 1
    per_fold = [len({v for f, v in zip(fold, units, strict=True) if f == k}) for k in range(3)]
    assert sorted(per_fold) == [2, 2, 3]  # 7 units dealt round-robin
    np.testing.assert_array_equal(fold, stats.fold_indices(units, 3, 0))
    assert not np.array_equal(fold, stats.fold_indices(units, 3, 1))
    assert stats.fold_indices(["a", "b"], folds=10, seed=0).tolist() in ([0, 1], [1, 0])
    assert stats.fold_indices(["a", "a"], folds=2, seed=0).tolist() == [0, 0]
    with pytest.raises(ValueError, match="folds=1"):
        stats.fold_indices(units, folds=1, seed=0)


def test_fold_statistics_score_each_fold_alone():
    values = np.arange(6.0)
    fold = np.array([0, 1, 0, 1, 2, 2])
    out = stats.fold_statistics(list(values), fold, lambda s: {"mean": float(np.mean(s))})
    np.testing.assert_allclose(out["mean"], [1.0, 2.0, 4.5])
    with pytest.raises(ValueError, match="5 folds for 6 samples"):
        stats.fold_statistics(list(values), fold[:5], np.mean)


def test_tukey_matches_scipy_documented_example():
    res = stats.tukey_groups(SCIPY_GROUPS)
    assert res.names == ["group1", "group2", "group0"]  # best mean first
    at = {name: k for k, name in enumerate(res.names)}

    def p(a, b):
        return round(float(res.pvalues[at[a], at[b]]), 3)

    assert p("group0", "group1") == p("group1", "group0") == 0.014
    assert p("group0", "group2") == 0.980
    assert p("group1", "group2") == 0.020
    np.testing.assert_allclose(np.diag(res.pvalues), 1.0)
    np.testing.assert_allclose(res.means, [30.88, 26.54, 26.28])
    assert res.best_group == ["group1"]
    assert res.letters == {"group1": "a", "group2": "b", "group0": "b"}
    low = stats.tukey_groups(SCIPY_GROUPS, higher_is_better=False)
    assert low.best_group == ["group0", "group2"]
    assert low.letters == {"group0": "a", "group2": "a", "group1": "b"}
    with pytest.raises(ValueError, match="group0"):
        stats.tukey_groups({"group0": [1.0], "group1": [1.0, 2.0]})


def _pvalues(g, significant):
    p = np.ones((g, g))
    for i, j in significant:
        p[i, j] = p[j, i] = 0.001
    return p


def test_compact_letters_hand_cases():
    assert stats.compact_letters(_pvalues(3, [])) == ["a", "a", "a"]
    assert stats.compact_letters(_pvalues(3, [(0, 1), (0, 2), (1, 2)])) == ["a", "b", "c"]
    assert stats.compact_letters(_pvalues(3, [(0, 2)])) == ["a", "ab", "b"]
    # A-C, A-D, B-D differ: columns {A, B}, {B, C}, {C, D}.
    assert stats.compact_letters(_pvalues(4, [(0, 2), (0, 3), (1, 3)])) == ["a", "ab", "bc", "c"]


def test_compact_letters_share_a_letter_iff_not_significant():
    rng = np.random.default_rng(0)
    g = 6
    pairs = list(itertools.combinations(range(g), 2))
    for _ in range(30):
        sig = [pr for pr in pairs if rng.random() < 0.4]
        letters = stats.compact_letters(_pvalues(g, sig))
        for i, j in pairs:
            shares = bool(set(letters[i]) & set(letters[j]))
            assert shares == ((i, j) not in sig), (sig, letters)
