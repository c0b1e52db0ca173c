"""Dataset statistics on a tiny dataset with hand-known counts; the figures are valid PNGs."""

import json

import cv2
import numpy as np
import pytest

from orchard.dataset import DatasetWriter
from orchard.dataset_stats import annotation_effort, dataset_statistics, write_statistics
from tests.tiny_dataset import camera, make_labels


@pytest.fixture
def tiny(tmp_path):
    """train: image a (2 labels: pitch 5 / yaw 5 / occ 0.12, pitch 35 / yaw 95 / occ 0.52, fruits
    (1, 0) and (1, 1)), image b (no labels); val: image c (1 label: pitch -44 / yaw -175 /
    occ 0.97, fruit (3, 0)); test: no images."""
    K, pose = camera(0)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.ones((6, 8))
    trees = {"train": [1, 2], "val": [3], "test": [0]}
    with DatasetWriter(tmp_path / "ds", "tiny", "mixed", {}, trees) as w:
        lab = make_labels([0.12, 0.52], 1, pitch_deg=[5, 35], yaw_deg=[5, 95])
        w.add("a", "train", 1, "original", rgb, depth, K, pose, lab)
        w.add("b", "train", 2, "rendered", rgb, depth, K, pose, make_labels([], 2))
        lab = make_labels([0.97], 3, pitch_deg=[-44], yaw_deg=[-175])
        w.add("c", "val", 3, "rendered", rgb, depth, K, pose, lab)
    return tmp_path / "ds"


def _nonzero(counts):
    return {i: c for i, c in enumerate(counts) if c}


def test_statistics_hand_counts(tiny):
    st = dataset_statistics(tiny)
    assert st["name"] == "tiny" and st["source"] == "mixed" and st["max_occlusion"] is None
    assert st["total"] == dict(images=3, labels=3, unique_fruits=3)
    tr, va, te = st["splits"]["train"], st["splits"]["val"], st["splits"]["test"]
    assert (tr["images"], tr["images_with_labels"], tr["labels"]) == (2, 1, 2)
    assert tr["labels_per_image"] == dict(mean=1.0, max=2)
    assert tr["trees"] == [1, 2] and tr["unique_fruits"] == 2
    assert tr["sources"] == {"original": 1, "rendered": 1}
    assert tr["calyx_visible"] == 1  # make_labels: visible where occlusion < 0.5
    assert tr["occlusion"]["mean"] == pytest.approx(0.32)
    assert tr["occlusion"]["median"] == pytest.approx(0.32)
    assert _nonzero(tr["occlusion"]["histogram"]["counts"]) == {2: 1, 10: 1}  # 0.05 bins
    assert _nonzero(tr["pitch_deg"]["counts"]) == {9: 1, 12: 1}  # [0, 10), [30, 40)
    assert _nonzero(tr["yaw_deg"]["counts"]) == {18: 1, 27: 1}  # [0, 10), [90, 100)
    counts = np.asarray(tr["pitch_yaw_deg"]["counts"])
    assert counts.shape == (18, 36) and counts.sum() == 2
    assert counts[9, 18] == 1 and counts[12, 27] == 1
    assert _nonzero(va["pitch_deg"]["counts"]) == {4: 1}  # [-50, -40)
    assert _nonzero(va["yaw_deg"]["counts"]) == {0: 1}  # [-180, -170)
    assert _nonzero(va["occlusion"]["histogram"]["counts"]) == {19: 1}
    assert (te["images"], te["labels"], te["occlusion"]["mean"]) == (0, 0, None)
    assert "annotation_effort" not in st


def test_statistics_with_occlusion_limit(tiny):
    st = dataset_statistics(tiny, max_occlusion=0.5)
    assert st["total"] == dict(images=3, labels=1, unique_fruits=1)
    assert st["splits"]["train"]["labels"] == 1 and st["splits"]["val"]["labels"] == 0
    assert st["splits"]["val"]["images_with_labels"] == 0


def test_annotation_effort():
    paper = annotation_effort(105, 28191)  # paper, table "annotation effort": 99.6 %
    assert round(100 * paper["reduction"], 1) == 99.6
    assert paper["labels_per_annotation"] == pytest.approx(268.49, abs=0.01)
    with pytest.raises(ValueError, match="positive"):
        annotation_effort(0, 10)


def test_write_statistics_figures(tiny, tmp_path):
    out = tmp_path / "stats"
    st = write_statistics(tiny, out, num_annotations=2)
    assert st["annotation_effort"] == dict(
        annotations=2, labels=3, labels_per_annotation=1.5, reduction=pytest.approx(1 / 3)
    )
    expected = ["orientation_train.png", "orientation_val.png", "orientation_test.png"]
    assert st["figures"] == expected + ["orientation_3d.png", "occlusion.png"]
    assert json.loads((out / "stats.json").read_text()) == json.loads(json.dumps(st))
    for name in st["figures"]:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 0
    assert sorted(p.name for p in out.iterdir()) == sorted(st["figures"] + ["stats.json"])
