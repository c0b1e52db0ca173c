"""Label-count subsampling and original/rendered mixing (the dataset-size experiment)."""

import os

import numpy as np
import pytest

from orchard.dataset import read_dataset
from orchard.dataset_sampling import mix, subsample
from tests.tiny_dataset import write_tiny

LIMIT = 0.9


def _specs(prefix, n_train, max_labels, seed):
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(n_train):
        occ = np.round(rng.uniform(0, 1, size=rng.integers(0, max_labels + 1)), 3)
        specs.append((f"{prefix}{i:02d}", "train", 1 + i % 2, occ))
    specs += [(f"{prefix}v0", "val", 3, [0.2]), (f"{prefix}t0", "test", 0, [0.3, 0.95])]
    return specs


@pytest.fixture(scope="module")
def parents(tmp_path_factory):
    root = tmp_path_factory.mktemp("parents")
    write_tiny(root / "orig", _specs("o", 16, 4, 0), source="original", name="orig")
    write_tiny(root / "rend", _specs("r", 60, 6, 1), source="rendered", name="rend")
    return read_dataset(root / "orig"), read_dataset(root / "rend")


def _train_counts(ds, limit=LIMIT):
    """{id: labels with occlusion <= limit} of the train split, counted by hand."""
    return {
        s.id: int(np.sum(np.asarray(ds.labels(s).occlusion) <= limit)) for s in ds.split("train")
    }


def _check_reaches(counts: dict, target: float):
    """The chosen samples reach the target, and the last one drawn was needed: removing the
    sample with most labels goes below the target."""
    total = sum(counts.values())
    assert total >= target
    assert total - max(counts.values(), default=0) < target


def test_subsample_reaches_the_target_deterministically(parents, tmp_path):
    orig, rend = parents
    ref = orig.num_labels("train", LIMIT)
    assert ref == sum(_train_counts(orig).values()) and ref > 10
    sub = subsample(rend, tmp_path / "a", 0.5, ref, seed=3, max_occlusion=LIMIT)
    again = subsample(rend, tmp_path / "b", 0.5, ref, seed=3, max_occlusion=LIMIT)
    other = subsample(rend, tmp_path / "c", 0.5, ref, seed=4, max_occlusion=LIMIT)
    ids = [s.id for s in sub.samples]
    assert ids == [s.id for s in again.samples]
    assert ids != [s.id for s in other.samples]
    counts = _train_counts(sub)
    _check_reaches(counts, 0.5 * ref)
    assert sub.info["source"] == "rendered" and sub.info["trees"] == rend.info["trees"]
    # val/test whole; stored labels whole (not filtered)
    assert [s.id for s in sub.samples if s.split != "train"] == ["rv0", "rt0"]
    assert sub.labels(sub.sample("rt0")).occlusion.tolist() == [0.3, 0.95]
    p = sub.info["provenance"]
    assert p["operation"] == "subsample" and p["seed"] == 3 and p["max_occlusion"] == LIMIT
    assert p["fraction"] == 0.5 and p["reference_labels"] == ref
    assert p["train"] == dict(
        images=len(counts), labels=sum(counts.values()), normalised=sum(counts.values()) / ref
    )
    assert p["parents"] == [dict(role="rendered", path=str(rend.path), name="rend")]
    s = sub.samples[0]
    assert os.path.samefile(sub.path / s.image, rend.path / rend.sample(s.id).image)


def test_subsample_with_the_original_val_and_test_splits(parents, tmp_path):
    """A rendered subset evaluated on photos: the same train draw as without eval_dataset, the
    original's val/test samples, 'mixed', ids prefixed by their source."""
    orig, rend = parents
    ref = orig.num_labels("train", LIMIT)
    plain = subsample(rend, tmp_path / "a", 0.5, ref, seed=3, max_occlusion=LIMIT)
    sub = subsample(rend, tmp_path / "b", 0.5, ref, seed=3, max_occlusion=LIMIT, eval_dataset=orig)
    assert [s.id for s in sub.split("train")] == [f"rendered-{s.id}" for s in plain.split("train")]
    want = [f"original-{s.id}" for s in orig.samples if s.split != "train"]
    assert [s.id for s in sub.samples if s.split != "train"] == want
    assert {s.source for s in sub.samples if s.split != "train"} == {"original"}
    assert sub.info["source"] == "mixed"
    p = sub.info["provenance"]
    assert p["eval_source"] == "original" and [q["role"] for q in p["parents"]] == [
        "rendered", "original"
    ]  # fmt: skip


def test_subsample_sets_are_nested_and_bounded(parents, tmp_path):
    orig, _ = parents
    small = subsample(orig, tmp_path / "s", 0.25, seed=0, max_occlusion=LIMIT)
    large = subsample(orig, tmp_path / "l", 0.75, seed=0, max_occlusion=LIMIT)
    ref = orig.num_labels("train", LIMIT)
    assert small.info["provenance"]["reference_labels"] == ref  # None: its own train split
    assert {s.id for s in small.split("train")} <= {s.id for s in large.split("train")}
    _check_reaches(_train_counts(small), 0.25 * ref)
    _check_reaches(_train_counts(large), 0.75 * ref)
    with pytest.raises(ValueError, match="fewer than the"):
        subsample(orig, tmp_path / "x", 1.5, seed=0, max_occlusion=LIMIT)
    with pytest.raises(ValueError, match="must be positive"):
        subsample(orig, tmp_path / "x", 0.0)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("fraction", [0.5, 2.0, 4.0])
def test_mix_proportions(parents, tmp_path, fraction):
    orig, rend = parents
    ref = orig.num_labels("train", LIMIT)
    target = fraction * ref
    mixed = mix(orig, rend, tmp_path / "m", fraction, ref, seed=1, max_occlusion=LIMIT)
    counts = _train_counts(mixed)
    c_orig = {k: v for k, v in counts.items() if k.startswith("original-")}
    c_rend = {k: v for k, v in counts.items() if k.startswith("rendered-")}
    assert len(c_orig) + len(c_rend) == len(counts)
    assert all(mixed.sample(k).source == "original" for k in c_orig)
    assert all(mixed.sample(k).source == "rendered" for k in c_rend)
    n_orig, n_rend = sum(c_orig.values()), sum(c_rend.values())
    if fraction < 2.0:  # half and half (paper: 25 % ... 200 %)
        _check_reaches(c_orig, target / 2)
        assert n_orig < ref
    else:  # all original images, rendered for the rest (paper: 200 % ... 500 %)
        assert len(c_orig) == len(orig.split("train")) and n_orig == ref
    _check_reaches(c_rend, target - n_orig)
    assert target <= n_orig + n_rend
    # val/test come from the original dataset, whole
    assert [s.id for s in mixed.samples if s.split != "train"] == ["original-ov0", "original-ot0"]
    assert mixed.info["source"] == "mixed"
    p = mixed.info["provenance"]
    assert p["operation"] == "mix" and p["fraction"] == fraction and p["eval_source"] == "original"
    assert p["train"]["original"] == dict(images=len(c_orig), labels=n_orig)
    assert p["train"]["rendered"] == dict(images=len(c_rend), labels=n_rend)
    assert [q["role"] for q in p["parents"]] == ["original", "rendered"]


def test_mix_original_half_matches_subsample(parents, tmp_path):
    orig, rend = parents
    mixed = mix(orig, rend, tmp_path / "m", 1.0, seed=5, max_occlusion=LIMIT, eval_source="both")
    sub = subsample(orig, tmp_path / "s", 0.5, seed=5, max_occlusion=LIMIT)
    from_orig = [s.id[len("original-") :] for s in mixed.split("train") if s.source == "original"]
    assert from_orig == [s.id for s in sub.split("train")]
    assert {s.id for s in mixed.split("test")} == {"original-ot0", "rendered-rt0"}


def test_mix_rejects_trees_in_different_splits(parents, tmp_path):
    orig, _ = parents
    bad = tmp_path / "bad"
    write_tiny(bad, [("b0", "train", 0, [0.1])], "rendered", {"train": [0], "test": [1]})
    with pytest.raises(ValueError, match="tree 0 is in split 'test' of one parent and 'train'"):
        mix(orig, bad, tmp_path / "m", 0.5)
