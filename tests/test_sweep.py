"""experiments.sweep / subsets / pipeline: how members group into vmapped chunks, which chunks a
process runs, member thresholds, configs, and the user-scene checks."""

import json
import pathlib

import ml_collections
import pytest

from configs import dataset_size_sweep, occlusion_sweep
from experiments import pipeline, subsets, sweep
from experiments.stages import Stage


def _members():
    return [
        dict(source=s, role=s, train_limit=lim, seed=0)
        for s in ("original", "rendered")
        for lim in (1.0, 0.95, 0.85)
    ]


def test_chunks_group_by_role_in_order():
    chunks = sweep.chunks(_members(), 2)
    assert [[m["role"] for m in c] for c in chunks] == [
        ["original", "original"], ["original"], ["rendered", "rendered"], ["rendered"]
    ]  # fmt: skip
    assert [m["train_limit"] for m in chunks[0] + chunks[1]] == [1.0, 0.95, 0.85]


def test_select_all_one_member_or_merge():
    c = ml_collections.ConfigDict(dict(sweep_index=-1, merge=False, members_per_run=6))
    assert len(sweep.select(_members(), c)) == 2
    c.sweep_index = 4
    assert sweep.select(_members(), c) == [[_members()[4]]]
    c.sweep_index = 6
    with pytest.raises(ValueError, match="sweep_index=6"):
        sweep.select(_members(), c)
    c.sweep_index, c.merge = -1, True
    assert sweep.select(_members(), c) == [[m] for m in _members()]


def test_member_thresholds_read_each_members_file(tmp_path):
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "test_metrics.json").write_text(json.dumps(dict(score_threshold=0.3)))
    assert sweep.member_thresholds(tmp_path, 1) == [0.3]
    for k, t in enumerate((0.2, 0.7)):
        (tmp_path / "eval" / f"member_{k}").mkdir()
        (tmp_path / "eval" / f"member_{k}" / "test_metrics.json").write_text(
            json.dumps(dict(score_threshold=t))
        )
    assert sweep.member_thresholds(tmp_path, 2) == [0.2, 0.7]


def test_train_config_carries_members_and_limits():
    config = occlusion_sweep.get_config("smoke")
    chunk = _members()[:2]
    cfg = sweep.train_config(config, "/data/x", chunk)
    assert cfg.dataset == "/data/x" and cfg.sweep_index == -1
    assert [m["train_occlusion_limit"] for m in cfg.sweep.members] == [1.0, 0.95]
    assert cfg.test_occlusion_limit == config.report_test_limit


@pytest.mark.parametrize("variant", ["default", "smoke", "paper"])
def test_configs_build(variant):
    occ = occlusion_sweep.get_config(variant)
    assert set(occ.sources) == {"original", "rendered"} and len(occ.test_limits) >= 3
    size = dataset_size_sweep.get_config(variant)
    assert set(size.fractions) == set(subsets.KINDS)
    with pytest.raises(ValueError, match="unknown"):
        occlusion_sweep.get_config("nope")


def test_paper_grids():
    occ = occlusion_sweep.get_config("paper")
    assert tuple(occ.train_limits) == (1.0, 0.95, 0.85, 0.75, 0.65, 0.55)
    assert len(occ.test_limits) == 13
    size = dataset_size_sweep.get_config("paper")
    assert tuple(size.fractions.mixed) == (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)


def test_role_names_round_trip():
    row = dict(role=subsets.role_name("mixed", 2.0, 1), seed=1, metrics={}, intervals={},
               predicted_axes=[], true_axes=[])  # fmt: skip

    class _Stage:
        info = dict(summary=dict(train_labels=123))

    out = subsets.size_row(row, {row["role"]: (None, _Stage(), None)})
    assert (out["kind"], out["fraction"], out["train_labels"]) == ("mixed", 2.0, 123)


def test_user_scene_and_splat_errors(tmp_path):
    config = occlusion_sweep.get_config("smoke")
    config.scene.kind, config.scene.path = "colmap", str(tmp_path)
    with pytest.raises(ValueError, match=r"images/ and sparse/ \(the model in sparse/0/"):
        pipeline.scene_stage(tmp_path / "work", config)
    config.scene.kind = "nerf"
    with pytest.raises(ValueError, match="'synthetic' or 'colmap'"):
        pipeline.scene_stage(tmp_path / "work", config)
    config.splat_ply = str(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="does not exist"):
        pipeline.splat_stage(tmp_path / "work", config, tmp_path, None)


def test_feasible_fraction_caps_at_what_the_parents_hold():
    assert subsets.feasible_fraction("original", 0.5, 100, 50, 100) == 0.5
    assert subsets.feasible_fraction("rendered", 1.0, 100, 50, 100) == pytest.approx(0.49)
    # mixed: half and half up to 2.0; with fewer rendered than original labels the rendered
    # half limits it, with more the whole of both does.
    assert subsets.feasible_fraction("mixed", 2.0, 100, 50, 100) == pytest.approx(0.98)
    assert subsets.feasible_fraction("mixed", 5.0, 100, 300, 100) == pytest.approx(3.92)
    assert subsets.feasible_fraction("mixed", 3.0, 100, 300, 100) == 3.0


def test_fractions_that_cap_alike_make_one_subset(monkeypatch):
    """Mixed x2..5 with 100 original and 62 rendered labels all cap to 2 x 62 x 0.98 / 100:
    one subset per seed, not four identical ones."""
    import types

    from orchard import dataset as dataset_lib

    counts = {"orig": 100, "rend": 62}
    monkeypatch.setattr(dataset_lib, "read_dataset", lambda path: types.SimpleNamespace(
        num_labels=lambda split, limit: counts[str(path)]))  # fmt: skip
    made = []

    def stage(workdir, config, kind, fraction, seed, prepared, reference):
        made.append((kind, fraction, seed))
        return Stage("subset", f"{kind}{fraction}{seed}", pathlib.Path("/x"))

    monkeypatch.setattr(subsets, "subset_stage", stage)
    config = ml_collections.ConfigDict(dict(
        train_limit=0.95, seeds=(0, 1),
        fractions=dict(original=(0.5, 1.0), rendered=(1.0,), mixed=(1.0, 2.0, 3.0, 4.0, 5.0)),
    ))  # fmt: skip
    prepared = {"original": ("orig", None), "rendered_full": ("rend", None)}
    roles, members, reference = subsets.size_roles("/w", config, prepared)
    assert reference == 100
    mixed = sorted({f for k, f, _ in made if k == "mixed"})
    assert mixed == [1.0, pytest.approx(2 * 62 * 0.98 / 100)]
    assert sorted({f for k, f, _ in made if k == "rendered"}) == [pytest.approx(0.62 * 0.98)]
    assert len(made) == 2 * (2 + 1 + 2) and len(members) == len(made) == len(roles)


def test_evaluate_member_rows_are_the_metrics_of_their_limit():
    """Four copies of a hand-made image from three photos: each row's metrics are
    metrics.evaluate's at its limit, identical images give zero-width intervals, and every fold
    scores what one image scores."""
    import types

    import numpy as np

    from freshnet_jax import metrics
    from tests.test_metrics import hand_image

    pred, labels = hand_image()
    pairs, units = [(pred, labels)] * 4, ["a.jpg", "a.jpg", "b.jpg", "c.jpg"]
    train_set = types.SimpleNamespace(
        path="train", split=lambda name: [0, 1], labels=lambda s, limit: labels
    )
    config = occlusion_sweep.get_config("smoke")
    config.test_limits = (1.0, 0.85)
    member = dict(source="rendered", role="rendered", train_limit=0.85, seed=0)
    rows = sweep.evaluate_member(pairs, units, train_set, member, config, threshold=0.5)
    assert [r["test_limit"] for r in rows] == [1.0, 0.85]
    axis = labels.axis.sum(0) / np.linalg.norm(labels.axis.sum(0))
    for row in rows:
        want = metrics.evaluate(pairs, row["test_limit"], score_threshold=0.5, constant_axis=axis)
        for k in ("f1", "neutral_f1", "precision", "recall", "position_error_mm"):
            assert row["metrics"][k] == pytest.approx(want[k], rel=1e-9), k
        low, high = row["intervals"]["neutral_f1"]
        assert low == pytest.approx(high) == pytest.approx(want["neutral_f1"])
        one = metrics.evaluate(pairs[:1], row["test_limit"], score_threshold=0.5)
        np.testing.assert_allclose(row["folds"]["neutral_f1"], [one["neutral_f1"]] * 3)
