"""benchmarks/freshnet_recall.py: locations counted in oriented boxes, the recall and decoding
tables."""

from types import SimpleNamespace

import numpy as np

from benchmarks.freshnet_recall import (
    TRUNCATION_GROUPS,
    candidate_rows,
    decoding_table,
    locations_in_boxes,
    num_locations,
    recall_table,
)
from freshnet_jax.model import default_model_config


def test_locations_in_a_rotated_box_by_hand():
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box x axis along (1, 1, 0)
    points = np.array(
        [
            [0.0, 0.0, 1.0],  # the centre
            [0.07, 0.07, 1.0],  # 0.099 along the box's x axis: inside (half size 0.1)
            [0.1, 0.0, 1.0],  # 0.071 along x and -0.071 along y: outside (half size 0.02)
            [0.0, 0.0, 1.04],  # 0.04 along z: outside (0.03), inside with a 0.011 margin
            [0.0, 0.0, 1.0],  # a location, but not valid
            [0.0, 0.0, 1.0],  # valid, but past num_locations
        ]
    )
    valid = np.array([True, True, True, True, False, True])
    centers, sizes = np.array([[0.0, 0.0, 1.0]]), np.array([[0.2, 0.04, 0.06]])
    args = (points, valid, 5, centers, sizes, rot[None])
    assert locations_in_boxes(*args, 0.0).tolist() == [2]
    assert locations_in_boxes(*args, 0.011).tolist() == [3]
    far = locations_in_boxes(points, valid, 5, centers + 1.0, sizes, rot[None], 0.0)
    assert far.tolist() == [0]


def test_num_locations_follows_the_detection_level():
    c = default_model_config()
    assert num_locations(c) == c.model.sa_centers[0] == 1024
    c.model.fp_channels = (128, 96, 96)  # a layer down to the points
    assert num_locations(c) == c.data.num_points == 8192


def test_recall_table_counts_each_label_once():
    # (occlusion, locations, best IoU, truncation): bins 0-0.2, 0.2-0.5, 0.5-0.7, 0.7-limit
    # (limit included).
    rows = np.array(
        [[0.0, 5, 0.9, 0.0], [0.1, 0, 0.2, 0.6], [0.3, 1, 0.6, 0.1], [0.6, 2, 0.4, 0.05],
         [0.85, 3, 0.7, 1.0], [0.7, 9, 0.1, 0.0]]
    )  # fmt: skip
    lines = recall_table(rows, 0.85)
    assert lines[1].split()[:3] == ["0%-20%", "2", "0.50"]
    assert "0.00 (1)" in lines[1] and "1.00 (1)" in lines[1]
    assert lines[2].split()[:3] == ["20%-50%", "1", "1.00"]
    assert lines[3].split()[:3] == ["50%-70%", "1", "0.00"]
    assert lines[4].split()[:3] == ["70%-85%", "2", "0.50"]
    assert lines[-1].split() == ["all", "6", "0.500"]
    cut = recall_table(rows, 0.85, 3, TRUNCATION_GROUPS)
    assert all(h in cut[0] for h, _, _ in TRUNCATION_GROUPS)
    assert cut[1].split()[3:] == ["1.00", "(1)", "nan", "(0)", "0.00", "(1)"]
    assert cut[2].split()[3:] == ["nan", "(0)", "1.00", "(1)", "nan", "(0)"]
    assert cut[4].split()[3:] == ["0.00", "(1)", "nan", "(0)", "1.00", "(1)"]  # truncation 1 in


def test_candidate_rows_and_decoding_table_by_hand():
    # Image 1: three labels (the last over the 85% limit), two candidates scoring 0.9 and 0.4;
    # image 2: no candidate; image 3: only a label over the limit (skipped, as label_rows does).
    images = [
        (SimpleNamespace(scores=np.array([0.9, 0.4, 0.5])),
         SimpleNamespace(occlusion=np.array([0.1, 0.6, 0.9]))),
        (SimpleNamespace(scores=np.zeros(0)), SimpleNamespace(occlusion=np.array([0.75]))),
        (SimpleNamespace(scores=np.array([0.8])), SimpleNamespace(occlusion=np.array([0.95]))),
    ]  # fmt: skip
    ious = [
        np.array([[0.3, 0.0, 0.9], [0.7, 0.6, 0.0], [0.0, 0.55, 0.0]]),
        np.zeros((0, 1)),
        np.array([[0.9]]),
    ]
    cand = candidate_rows(images, ious, 0.5, 0.85)
    # label 1: best 0.7 (the 0.4 candidate), 0.3 above the threshold; label 2: 0.6 / 0.55 (the
    # candidate scoring the threshold itself counts); image 2's label: nothing at all.
    np.testing.assert_allclose(cand, [[0.7, 0.3], [0.6, 0.55], [0.0, 0.0]])
    rows = np.array([[0.1, 4, 0.0, 0.0], [0.6, 2, 0.8, 0.0], [0.75, 1, 0.0, 0.0]])  # recall 1/3
    lines = decoding_table(rows, cand, 0.85)
    assert lines[1].split() == ["0%-20%", "1", "0.000", "1.000", "0.000"]
    assert lines[2].split()[:2] == ["20%-50%", "0"] and lines[2].split()[2:] == ["nan"] * 3
    assert lines[3].split() == ["50%-70%", "1", "1.000", "1.000", "1.000"]
    assert lines[4].split() == ["70%-85%", "1", "0.000", "0.000", "0.000"]
    assert lines[5].split() == ["all", "3", "0.333", "0.667", "0.333"]


def test_benchmark_settings_are_recorded_checked_and_rebuild_the_config(tmp_path):
    """benchmarks.freshnet records what it trained with; a resume asking for other settings is
    refused naming the file; the recall script rebuilds the same config from it."""
    import pytest

    import benchmarks

    settings = dict(variant="smoke", max_steps=7, batch_size=2,
                    set=["data.source_size=(325,325)", "seed=2"])  # fmt: skip
    benchmarks.save_settings(str(tmp_path), settings)
    benchmarks.save_settings(str(tmp_path), dict(settings))  # the same: a resume
    assert benchmarks.load_settings(str(tmp_path)) == settings
    with pytest.raises(SystemExit, match="benchmark_settings.json: the workdir was trained"):
        benchmarks.save_settings(str(tmp_path), dict(settings, set=["seed=3"]))
    config = benchmarks.freshnet_config(benchmarks.load_settings(str(tmp_path)))
    assert config.max_steps == 7 and config.data.batch_size == 2 and config.seed == 2
    assert tuple(config.data.source_size) == (325, 325)
    assert benchmarks.load_settings(str(tmp_path / "none")) is None
