"""Tests of the sweep reports: CSVs, Tukey groups, ranks, figures and REPORT.md sections."""

import csv
import pathlib
import re

import numpy as np
import pytest
from PIL import Image

from experiments.analysis import report, sweep_rows

TRAIN_LIMITS = (1.0, 0.95, 0.55)
TEST_LIMITS = (1.0, 0.95, 0.85, 0.5)
# Neutral F1 of each train limit: 0.95 is clearly best, 0.55 clearly worst (sd of folds 0.005).
TRUE_NEUTRAL_F1 = {1.0: 0.85, 0.95: 0.90, 0.55: 0.70}
K = 10  # folds
EDGES = [0.0, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]


def _metrics(rng, nf1):
    m = {name: float(rng.uniform(1, 40)) for name in sweep_rows.METRIC_NAMES}
    m.update(f1=nf1 - 0.05, neutral_f1=nf1, precision=nf1, recall=nf1, num_labels=500)
    return m


def _intervals(m):
    return {k: [m[k] - 0.01, m[k] + 0.01] for k in ("f1", "neutral_f1", "angle_error_deg")}


def fake_occlusion_rows(seed=0):
    """2 sources x 3 train limits x 4 test limits, one seed, K fold scores, per_bin everywhere."""
    rng = np.random.default_rng(seed)
    rows = []
    for source in ("original", "rendered"):
        for tr in TRAIN_LIMITS:
            for te in TEST_LIMITS:
                folds = TRUE_NEUTRAL_F1[tr] - 0.02 * (1 - te) + 0.005 * rng.standard_normal(K)
                m = _metrics(rng, float(folds.mean()))
                per_bin = {
                    "edges": EDGES,
                    "num_labels": [10] * 8,
                    "recall": list(np.linspace(0.95, 0.5, 8)),
                    "position_error_mm": list(np.linspace(5, 12, 8)),
                    "angle_error_deg": [45.0] * 8,
                    "intervals": {"recall": [np.linspace(0.9, 0.45, 8), np.linspace(1, 0.55, 8)]},
                }
                rows.append(
                    dict(
                        source=source,
                        train_limit=tr,
                        seed=0,
                        test_limit=te,
                        metrics=m,
                        intervals=_intervals(m),
                        folds={"neutral_f1": list(folds), "f1": list(folds - 0.05)},
                        per_bin=per_bin,
                    )
                )
    return rows


FRACTIONS = {"original": (0.125, 0.25, 0.5, 1.0), "rendered": (0.125, 1.0), "mixed": (0.25, 2.0)}


def fake_dataset_size_rows():
    rng = np.random.default_rng(1)
    rows = []
    for kind, fractions in FRACTIONS.items():
        for f in fractions:
            for seed in (0, 1):
                m = _metrics(rng, 0.8 + 0.01 * f)
                axes = rng.standard_normal((30, 3))
                rows.append(
                    dict(
                        kind=kind,
                        fraction=f,
                        train_labels=int(1000 * f),
                        seed=seed,
                        metrics=m,
                        intervals=_intervals(m),
                        predicted_axes=(
                            axes / np.linalg.norm(axes, axis=1, keepdims=True)
                        ).tolist(),
                        true_axes=np.tile([1.0, 0.0, 0.0], (30, 1)).tolist(),
                    )
                )
    return rows


CONTEXT = dict(
    commands=["python -m experiments.occlusion_sweep --workdir=W"], configs={"c": {"a": 1}}
)
SIZE_CONTEXT = dict(
    commands=["python -m experiments.dataset_size_sweep --workdir=W"],
    configs={"size": "x = 1"},
    train_limit=0.95,
    test_limit=0.85,
    manual_annotations=42,
    labels_produced=12345,
)


@pytest.fixture(scope="module")
def outdir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    report.write_occlusion_report(fake_occlusion_rows(), out, CONTEXT)
    report.write_dataset_size_report(fake_dataset_size_rows(), out, SIZE_CONTEXT)
    return out


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_csvs_have_expected_rows_and_columns(outdir):
    sweep = _read(outdir / "occlusion_sweep.csv")
    assert len(sweep) == 2 * 3 * 4
    assert {"source", "train_limit", "test_limit", "num_seeds", "f1_low", "neutral_f1_high"} <= set(
        sweep[0]
    )
    assert set(sweep_rows.METRIC_NAMES) <= set(sweep[0])
    first = [r for r in sweep if r["source"] == "original" and float(r["train_limit"]) == 0.95]
    assert len(first) == 4
    assert len(_read(outdir / "best_groups.csv")) == 2 * 4
    train = _read(outdir / "train_performance.csv")
    assert len(train) == 2 * 3
    assert {"letters", "average_rank", "best_group_count", "neutral_f1"} <= set(train[0])
    size = _read(outdir / "dataset_size.csv")
    assert [(r["kind"], float(r["fraction"])) for r in size] == [
        (k, f) for k, fs in FRACTIONS.items() for f in fs
    ]
    assert all(r["num_seeds"] == "2" for r in size)


def test_best_group_holds_the_clearly_best_limit(outdir):
    for row in _read(outdir / "best_groups.csv"):
        group = row["best_group"].split(";")
        assert "95" in group and "55" not in group, row
        assert float(row["best_train_limit"]) == 0.95


def test_letters_and_ranks_of_the_train_limits(outdir):
    train = {
        (r["source"], float(r["train_limit"])): r for r in _read(outdir / "train_performance.csv")
    }
    for source in ("original", "rendered"):
        best, mid, worst = (train[(source, t)] for t in (0.95, 1.0, 0.55))
        assert not set(best["letters"]) & set(worst["letters"])
        assert not set(best["letters"]) & set(mid["letters"])
        # 0.95 beats both others at every test limit, 1.0 beats 0.55: ranks 1, 2, 3.
        assert [float(r["average_rank"]) for r in (best, mid, worst)] == [1.0, 2.0, 3.0]
        assert best["best_group_count"] == "4" and worst["best_group_count"] == "0"


def test_significance_ranks_hand_case():
    # Test limit A: groups 0 and 1 do not differ (p = 0.3); both beat group 2.
    p_a = np.array([[1.0, 0.3, 0.001], [0.3, 1.0, 0.01], [0.001, 0.01, 1.0]])
    ranks_a = sweep_rows.significance_ranks([0.9, 0.85, 0.7], p_a, 0.05)
    np.testing.assert_array_equal(ranks_a, [1.0, 1.0, 3.0])
    # Test limit B: all differ; order 1 > 2 > 0.
    p_b = np.full((3, 3), 0.001)
    ranks_b = sweep_rows.significance_ranks([0.7, 0.9, 0.8], p_b, 0.05)
    np.testing.assert_array_equal(ranks_b, [3.0, 1.0, 2.0])
    np.testing.assert_allclose(np.mean([ranks_a, ranks_b], axis=0), [2.0, 1.0, 2.5])


def _one_test_limit(folds_by_train: dict):
    """Occlusion rows of one source and test limit, {train limit: fold scores}."""
    rows = []
    for tr, folds in folds_by_train.items():
        m = _metrics(np.random.default_rng(0), float(np.nanmean(folds)))
        rows.append(sweep_rows.OcclusionRow.from_dict(dict(
            source="rendered", train_limit=tr, seed=0, test_limit=0.85, metrics=m,
            intervals=_intervals(m), folds={"neutral_f1": list(folds), "f1": list(folds)},
        )))  # fmt: skip
    return rows


def test_tukey_runs_on_fold_scores_so_a_small_difference_stays_insignificant():
    """Two train limits 0.01 apart with a fold spread of 0.03: one best group. (On bootstrap
    replicates of the same spread, the old observations, HSD called this significant once
    there were enough resamples, since it divided their spread by sqrt(R) again.)"""
    rng = np.random.default_rng(4)
    base = 0.03 * rng.standard_normal(10)
    rows = _one_test_limit({1.0: 0.51 + base + 0.01 * rng.standard_normal(10),
                            0.95: 0.50 + base + 0.03 * rng.standard_normal(10)})  # fmt: skip
    best, _ = sweep_rows.occlusion_statistics(rows)
    assert sorted(best[0]["best_group"].split(";")) == ["100", "95"]


def test_a_fold_without_labels_is_dropped_from_every_train_limit_alike():
    """A NaN fold of the worst model (no labels there) leaves it ranked last: its mean and the
    others' are taken over the same, finite folds."""
    folds = {1.0: np.full(6, 0.5), 0.85: np.full(6, 0.4), 0.55: np.full(6, 0.1)}
    folds = {k: v + 0.001 * np.arange(6) for k, v in folds.items()}
    folds[0.55][2] = np.nan
    rows = _one_test_limit(folds)
    best, train = sweep_rows.occlusion_statistics(rows)
    assert best[0]["best_group"] == "100"
    assert [r["average_rank"] for r in train] == [1.0, 2.0, 3.0]


def test_rows_without_fold_scores_are_refused():
    row = fake_occlusion_rows()[0]
    del row["folds"]
    with pytest.raises(ValueError, match="no 'folds'"):
        sweep_rows.OcclusionRow.from_dict(row)


def test_figures_are_valid_pngs(outdir):
    pngs = sorted((outdir / "figures").glob("*.png"))
    assert len(pngs) == 2 + 2 + 2 + 3
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", p
        with Image.open(p) as im:
            im.verify()


def test_report_links_exist_and_tables_present(outdir):
    text = (outdir / "REPORT.md").read_text()
    links = re.findall(r"\]\(([^)]+)\)", text)
    assert any(link.endswith(".png") for link in links)
    for link in links:
        assert (outdir / link).is_file(), link
    assert "Table 2" in text and "Table 3" in text and "Table 4" in text
    assert "28,191" in text and "12,345" in text and "| 42 |" in text
    assert "experiments.occlusion_sweep" in text and "x = 1" in text


def test_rewriting_one_section_keeps_the_other(outdir, tmp_path):
    for f in ("sections", "figures"):
        (tmp_path / f).mkdir()
        for p in (outdir / f).iterdir():
            (tmp_path / f / p.name).write_bytes(p.read_bytes())
    rerun = [r for r in fake_occlusion_rows(seed=3) if r["source"] == "original"]
    report.write_occlusion_report(rerun, tmp_path, dict(CONTEXT, notes="RERUN"))
    text = (tmp_path / "REPORT.md").read_text()
    assert "RERUN" in text
    assert (outdir / "sections" / "dataset_size.md").read_text() in text
    occ, size = text.index("## Label occlusion"), text.index("## Dataset size")
    assert occ < size and text.count("## Dataset size") == 1 and text.count("## Label occ") == 1


def test_bad_rows_raise_clear_errors(tmp_path):
    rows = fake_occlusion_rows()
    del rows[5]["metrics"]["recall"]
    with pytest.raises(ValueError, match=r"occlusion row 5.*recall"):
        report.write_occlusion_report(rows, tmp_path, CONTEXT)
    rows = fake_occlusion_rows()[:-1]  # one (train, test) cell missing
    with pytest.raises(ValueError, match="not every train limit has every test limit"):
        report.write_occlusion_report(rows, tmp_path, CONTEXT)
    with pytest.raises(ValueError, match="occlusion limit 95"):
        sweep_rows.OcclusionRow.from_dict(dict(fake_occlusion_rows()[0], test_limit=95))


def test_pct_and_jsonl_round_trip(tmp_path):
    assert [sweep_rows.pct(x) for x in (1.0, 0.999, 0.95, 0.125)] == ["100", "99.9", "95", "12.5"]
    path = pathlib.Path(tmp_path) / "rows.jsonl"
    import json

    rows = fake_dataset_size_rows()[:3]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert sweep_rows.read_jsonl(path) == rows


def test_seeds_are_averaged_and_so_are_their_folds():
    rows0 = fake_occlusion_rows()
    rows1 = [
        dict(r, seed=1, metrics=dict(r["metrics"], f1=r["metrics"]["f1"] + 0.1)) for r in rows0
    ]
    parsed = [sweep_rows.OcclusionRow.from_dict(r) for r in rows0 + rows1]
    table = sweep_rows.occlusion_table(parsed)
    assert len(table) == 24 and all(r["num_seeds"] == 2 for r in table)
    first = next(r for r in table if (r["train_limit"], r["test_limit"]) == (1.0, 1.0))
    np.testing.assert_allclose(first["f1"], rows0[0]["metrics"]["f1"] + 0.05)
    samples = sweep_rows.fold_samples(parsed)
    assert all(v.shape == (K,) for v in samples.values())
    np.testing.assert_allclose(samples[("original", 1.0, 1.0)], rows0[0]["folds"]["neutral_f1"])


def test_rows_in_the_shape_of_metrics_evaluate_and_percentile_interval():
    """per_bin inside metrics and its intervals inside intervals['per_bin'] read the same."""
    row = fake_occlusion_rows()[0]
    per_bin = dict(row["per_bin"])
    bin_ivs = per_bin.pop("intervals")
    moved = dict(
        row,
        per_bin=None,
        metrics=dict(row["metrics"], per_bin={k: np.asarray(v) for k, v in per_bin.items()}),
        intervals=dict(row["intervals"], per_bin={"recall": tuple(bin_ivs["recall"])}),
    )
    a = sweep_rows.bins_average([sweep_rows.OcclusionRow.from_dict(row)])
    b = sweep_rows.bins_average([sweep_rows.OcclusionRow.from_dict(moved)])
    assert a.keys() == b.keys() and "recall_low" in a and "angle_error_deg_low" not in a
    for k in a:
        np.testing.assert_allclose(a[k], b[k])
    np.testing.assert_allclose(a["recall_high"], np.linspace(1, 0.55, 8))
