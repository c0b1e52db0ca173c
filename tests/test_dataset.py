"""Dataset writer and reader: round trip, atomicity, ids, read errors, occlusion filtering."""

import json
import os

import cv2
import numpy as np
import pytest

from freshnet_jax.geometry import box_truncation
from orchard.dataset import (
    LABEL_FIELDS,
    DatasetWriter,
    Labels,
    filter_occlusion,
    read_dataset,
)
from tests.tiny_dataset import camera, make_labels, write_tiny

SPECS = [
    ("a0", "train", 1, [0.1, 0.95, 0.5]),
    ("a1", "train", 2, []),
    ("t0", "test", 0, [0.99]),
]


def _assert_labels_equal(a: Labels, b: Labels):
    for k in LABEL_FIELDS:
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        assert x.shape == y.shape and np.array_equal(x, y), k


def test_round_trip(tmp_path):
    written = write_tiny(tmp_path / "ds", SPECS)
    ds = read_dataset(tmp_path / "ds")
    assert [s.id for s in ds.samples] == ["a0", "a1", "t0"]
    assert [s.id for s in ds.split("train")] == ["a0", "a1"]
    assert ds.split("val") == []
    assert ds.info["name"] == "tiny" and ds.info["source"] == "original"
    assert ds.info["trees"] == {"train": [1, 2], "val": [3], "test": [0]}
    assert ds.info["config"] == {"made_by": "tests"}
    assert ds.info["num_samples"] == {"train": 2, "val": 0, "test": 1}
    assert ds.info["num_labels"] == {"train": 3, "val": 0, "test": 1}
    for s in ds.samples:
        rgb, depth, K, pose, labels = written[s.id]
        assert (s.width, s.height, s.source) == (8, 6, "original")
        assert s.image == f"images/{s.id}.png" and s.depth == f"depth/{s.id}.png"
        np.testing.assert_array_equal(ds.image(s), rgb)
        d = ds.depth(s)
        assert d.dtype == np.float32 and d.shape == (6, 8) and d[0, 0] == 0.0
        assert np.max(np.abs(d - depth)) <= 0.0005 + 1e-6
        assert np.array_equal(s.K, K) and np.array_equal(s.cam_from_world, pose)
        _assert_labels_equal(ds.labels(s), labels)
    assert ds.sample("a0").origin == "photo0.jpg"
    assert len(ds.labels(ds.sample("a1"))) == 0
    assert ds.labels(ds.sample("a1")).rotation.shape == (0, 3, 3)


def test_truncation_round_trip_and_old_label_files(tmp_path):
    K, pose = camera(0)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.ones((6, 8))
    labels = make_labels([0.1, 0.2, 0.3], truncation=[0.0, 0.25, 1.0])
    with DatasetWriter(tmp_path / "ds", "n", "original", {}, {"train": [0]}) as w:
        w.add("x", "train", 0, "original", rgb, depth, K, pose, labels)
    ds = read_dataset(tmp_path / "ds")
    _assert_labels_equal(ds.labels(ds.samples[0]), labels)
    # A labels file written before the field existed: the reader computes it from the boxes.
    path = tmp_path / "ds/labels/x.json"
    rows = json.loads(path.read_text())
    path.write_text(json.dumps([{k: v for k, v in r.items() if k != "truncation"} for r in rows]))
    old = read_dataset(tmp_path / "ds").labels(ds.samples[0])
    expected = box_truncation(labels.center, labels.size, labels.rotation, K, 8, 6)
    np.testing.assert_array_equal(old.truncation, expected)
    assert np.all(np.isfinite(expected)) and not np.array_equal(expected, labels.truncation)


def test_depth_clipping_and_missing(tmp_path):
    K, pose = camera(0, 2, 1)
    depth = np.array([[70.0, np.nan]])
    rgb = np.zeros((1, 2, 3), np.uint8)
    with DatasetWriter(tmp_path / "ds", "d", "rendered", {}, {"train": [0]}) as w:
        w.add("x", "train", 0, "rendered", rgb, depth, K, pose, Labels.empty())
    ds = read_dataset(tmp_path / "ds")
    np.testing.assert_allclose(ds.depth(ds.samples[0]), [[65.535, 0.0]], atol=1e-6)
    raw = cv2.imread(str(tmp_path / "ds/depth/x.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[65535, 0]]


def _siblings(parent):
    return sorted(p.name for p in parent.iterdir())


def test_exception_leaves_no_dataset_and_keeps_the_old_one(tmp_path):
    K, pose = camera(0)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.ones((6, 8))
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(tmp_path / "new", "n", "original", {}, {"train": [1]}) as w:
            w.add("x", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
            raise RuntimeError("boom")
    assert _siblings(tmp_path) == []

    write_tiny(tmp_path / "ds", SPECS)
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(tmp_path / "ds", "n", "original", {}, {"train": [1]}) as w:
            w.add("x", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
            raise RuntimeError("boom")
    assert _siblings(tmp_path) == ["ds"]
    assert [s.id for s in read_dataset(tmp_path / "ds").samples] == ["a0", "a1", "t0"]

    # a clean exit replaces the old dataset entirely
    with DatasetWriter(tmp_path / "ds", "n", "original", {}, {"train": [1]}) as w:
        w.add("x", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
    assert _siblings(tmp_path) == ["ds"]
    assert sorted(os.listdir(tmp_path / "ds/images")) == ["x.png"]
    assert [s.id for s in read_dataset(tmp_path / "ds").samples] == ["x"]


def test_refuses_to_replace_a_folder_that_is_no_dataset(tmp_path):
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep/precious.txt").write_text("x")
    with pytest.raises(ValueError, match="no dataset"):
        with DatasetWriter(tmp_path / "keep", "n", "original", {}, {"train": [1]}):
            pass
    assert (tmp_path / "keep/precious.txt").read_text() == "x"


def test_writer_rejects_bad_samples(tmp_path):
    K, pose = camera(0)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.ones((6, 8))
    trees = {"train": [1], "test": [0]}
    with pytest.raises(ValueError, match="listed twice"):
        DatasetWriter(tmp_path / "ds", "n", "original", {}, {"train": [1], "test": [1]})
    with pytest.raises(ValueError, match="source"):
        DatasetWriter(tmp_path / "ds", "n", "photos", {}, trees)
    with DatasetWriter(tmp_path / "ds", "n", "original", {}, trees) as w:
        w.add("x", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="'x': duplicate sample id"):
            w.add("x", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="tree 0 is not in split 'train'"):
            w.add("y", "train", 0, "original", rgb, depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="ids must match"):
            w.add("../y", "train", 1, "original", rgb, depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="source 'rendered' in a 'original'"):
            w.add("y", "train", 1, "rendered", rgb, depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="rgb must be uint8"):
            w.add("y", "train", 1, "original", rgb.astype(float), depth, K, pose, Labels.empty())
        with pytest.raises(ValueError, match="depth shape"):
            w.add("y", "train", 1, "original", rgb, depth[:3], K, pose, Labels.empty())
        with pytest.raises(ValueError, match="occlusion must lie in"):
            w.add("y", "train", 1, "original", rgb, depth, K, pose, make_labels([1.5]))
        cut = make_labels([0.1, 0.2], truncation=[0.3, np.nan])
        with pytest.raises(ValueError, match="truncation must lie in"):
            w.add("y", "train", 1, "original", rgb, depth, K, pose, cut)
        rolled = make_labels([0.1, 0.2])
        rolled.rotation = rolled.rotation.copy()
        rolled.rotation[1, :, 1:] *= -1  # the same axis, turned 180 degrees about it
        with pytest.raises(ValueError, match=r"'y': labels \[1\] have a rotation that is not"):
            w.add("y", "train", 1, "original", rgb, depth, K, pose, rolled)
        with pytest.raises(ValueError, match="cam_from_world"):
            w.add("y", "train", 1, "original", rgb, depth, K, pose[:3], Labels.empty())
        with pytest.raises(ValueError, match="'y' K: not a pinhole intrinsic matrix"):
            w.add("y", "train", 1, "original", rgb, depth, K * 0, pose, Labels.empty())
    assert [s.id for s in read_dataset(tmp_path / "ds").samples] == ["x"]


def test_add_files_links_without_reencoding(tmp_path):
    write_tiny(tmp_path / "src", SPECS)
    src = read_dataset(tmp_path / "src")
    with DatasetWriter(tmp_path / "dst", "copy", "original", {}, src.info["trees"]) as w:
        w.add_from(src, src.sample("a0"), "b0")
        s = src.sample("t0")
        img, dep, bad = src.path / s.image, src.path / s.depth, src.path / "labels/a0.json"
        cam = (s.K, s.cam_from_world)
        w.add_files("b1", "test", 0, "original", img, dep, *cam, make_labels([0.2, 0.3]), "re-l")
        with pytest.raises(ValueError, match="labels/a0.json: not a PNG"):
            w.add_files("b2", "test", 0, "original", bad, dep, *cam, Labels.empty())
        with pytest.raises(ValueError, match="16-bit grey"):
            w.add_files("b2", "test", 0, "original", img, img, *cam, Labels.empty())
    dst = read_dataset(tmp_path / "dst")
    a0, b0 = src.sample("a0"), dst.sample("b0")
    for rel_a, rel_b in ((a0.image, b0.image), (a0.depth, b0.depth)):
        assert (src.path / rel_a).read_bytes() == (dst.path / rel_b).read_bytes()
        assert os.path.samefile(src.path / rel_a, dst.path / rel_b)  # hard link, same fs
    assert (b0.width, b0.height) == (8, 6) and np.array_equal(b0.K, a0.K)
    _assert_labels_equal(dst.labels(b0), src.labels(a0))
    assert len(dst.labels(dst.sample("b1"))) == 2 and dst.sample("b1").origin == "re-l"


def test_occlusion_filtering(tmp_path):
    lab = make_labels([0.1, 0.95, 0.5, 0.951])
    np.testing.assert_array_equal(filter_occlusion(lab, 0.95).occlusion, [0.1, 0.95, 0.5])
    assert filter_occlusion(lab, 0.95).fruit_id.tolist() == [0, 1, 2]
    assert filter_occlusion(lab, None) is lab
    assert len(filter_occlusion(lab, 0.0)) == 0
    write_tiny(tmp_path / "ds", SPECS)
    ds = read_dataset(tmp_path / "ds")
    a0 = ds.sample("a0")
    assert ds.labels(a0, max_occlusion=0.5).occlusion.tolist() == [0.1, 0.5]
    assert ds.labels(a0).occlusion.tolist() == [0.1, 0.95, 0.5]  # stored whole
    assert ds.num_labels("train") == 3
    assert ds.num_labels("train", 0.95) == 3
    assert ds.num_labels("train", 0.55) == 2
    assert ds.num_labels("test", 0.95) == 0 and ds.num_labels("test") == 1
    with pytest.raises(ValueError, match="no split 'dev'"):
        ds.split("dev")


@pytest.fixture
def ds_path(tmp_path):
    write_tiny(tmp_path / "ds", SPECS)
    return tmp_path / "ds"


def _rewrite_line(path, index, fn):
    lines = (path / "samples.jsonl").read_text().splitlines()
    lines[index] = fn(lines[index])
    (path / "samples.jsonl").write_text("\n".join(lines) + "\n")


def _drop_field(line, key):
    d = json.loads(line)
    del d[key]
    return json.dumps(d)


def _set_field(line, key, value):
    return json.dumps({**json.loads(line), key: value})


def test_read_errors_name_the_file(ds_path):
    good = (ds_path / "samples.jsonl").read_text()
    _rewrite_line(ds_path, 2, lambda line: line.replace('"split": "test"', '"split": "dev"'))
    with pytest.raises(ValueError, match="samples.jsonl:3: split 'dev' not in"):
        read_dataset(ds_path)
    (ds_path / "samples.jsonl").write_text(good)
    _rewrite_line(ds_path, 0, lambda line: _set_field(line, "K", [[0, 0, 1]] * 3))
    with pytest.raises(ValueError, match="samples.jsonl:1 K: not a pinhole intrinsic matrix"):
        read_dataset(ds_path)
    (ds_path / "samples.jsonl").write_text(good)
    (ds_path / "images/a1.png").unlink()
    with pytest.raises(ValueError, match=f"{ds_path}/images/a1.png: missing"):
        read_dataset(ds_path)
    (ds_path / "labels/t0.json").unlink()
    _rewrite_line(ds_path, 1, lambda line: "")  # drop a1 (blank lines are skipped)
    with pytest.raises(ValueError, match=f"{ds_path}/labels/t0.json: missing"):
        read_dataset(ds_path)
    _rewrite_line(ds_path, 2, lambda line: line[:-5])
    with pytest.raises(ValueError, match=f"{ds_path}/samples.jsonl:3: not valid JSON"):
        read_dataset(ds_path)
    _rewrite_line(ds_path, 2, lambda line: "")
    _rewrite_line(ds_path, 0, lambda line: _drop_field(line, "K"))
    with pytest.raises(ValueError, match=r"samples.jsonl:1: missing field\(s\) \['K'\]"):
        read_dataset(ds_path)
    (ds_path / "samples.jsonl").unlink()
    with pytest.raises(ValueError, match=f"{ds_path}/samples.jsonl: missing"):
        read_dataset(ds_path)
    (ds_path / "dataset.json").unlink()
    with pytest.raises(ValueError, match=f"{ds_path}/dataset.json: missing"):
        read_dataset(ds_path)


def test_lazy_read_errors_name_the_file(ds_path):
    ds = read_dataset(ds_path)
    a0 = ds.sample("a0")
    rows = json.loads((ds_path / "labels/a0.json").read_text())
    rows[2]["rotation"] = (np.asarray(rows[2]["rotation"]) * [1, -1, -1]).tolist()
    (ds_path / "labels/a0.json").write_text(json.dumps(rows))  # a non-canonical roll
    with pytest.raises(ValueError, match=f"{ds_path}/labels/a0.json: labels \\[2\\] have a rot"):
        ds.labels(a0)
    (ds_path / "labels/a0.json").write_text('[{"fruit_id": 3}]')
    with pytest.raises(ValueError, match=f"{ds_path}/labels/a0.json: bad labels file"):
        ds.labels(a0)
    (ds_path / "labels/a0.json").unlink()
    with pytest.raises(ValueError, match=f"{ds_path}/labels/a0.json: missing"):
        ds.labels(a0)
    cv2.imwrite(str(ds_path / "depth/a0.png"), np.zeros((6, 8), np.uint8))
    with pytest.raises(ValueError, match=f"{ds_path}/depth/a0.png: expected uint16"):
        ds.depth(a0)
    (ds_path / "images/a0.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=f"{ds_path}/images/a0.png: missing or unreadable"):
        ds.image(a0)
