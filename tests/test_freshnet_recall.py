"""benchmarks/freshnet_recall.py: locations counted in oriented boxes, the recall table."""

import numpy as np

from benchmarks.freshnet_recall import (
    TRUNCATION_GROUPS,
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
