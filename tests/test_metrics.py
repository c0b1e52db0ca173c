"""Tests of freshnet_jax.metrics on hand-built images with exact expected values."""

import numpy as np
import pytest

from freshnet_jax import geometry, metrics
from orchard.dataset import Labels

SIZE = 0.08


def axis_deg(pitch, yaw):
    return geometry.axis_from_pitch_yaw(np.radians(pitch), np.radians(yaw))


def make_labels(centers, axes, occlusion, calyx_visible=None, truncation=None):
    """Labels of axis-aligned 8 cm cubes (the axes are independent of the boxes here);
    truncation [L], default 0."""
    centers, axes = np.asarray(centers, float), np.asarray(axes, float)
    pitch, yaw = geometry.pitch_yaw_from_axis(axes)
    n = len(centers)
    calyx_visible = [True] * n if calyx_visible is None else calyx_visible
    truncation = [0.0] * n if truncation is None else truncation
    rows = [
        dict(
            fruit_id=i,
            tree=0,
            bbox2d=[0, 0, 1, 1],
            center=centers[i].tolist(),
            size=[SIZE] * 3,
            rotation=np.eye(3).tolist(),
            axis=axes[i].tolist(),
            pitch=float(pitch[i]),
            yaw=float(yaw[i]),
            calyx_uv=[0.5, 0.5],
            calyx_visible=bool(calyx_visible[i]),
            occlusion=float(occlusion[i]),
            fruit_px=100,
            truncation=float(truncation[i]),
        )
        for i in range(n)
    ]
    return Labels.from_json(rows)


def make_predictions(centers, axes, scores, sizes=None):
    centers = np.asarray(centers, float).reshape(-1, 3)
    n = len(centers)
    sizes = np.full((n, 3), SIZE) if sizes is None else np.asarray(sizes, float)
    return metrics.Predictions(
        centers=centers,
        sizes=sizes,
        rotations=np.tile(np.eye(3), (n, 1, 1)),
        axes=np.asarray(axes, float).reshape(n, 3),
        scores=np.asarray(scores, float),
    )


LABEL_CENTERS = [[0.0, 0.0, 1.0], [0.2, 0.0, 1.0], [0.4, 0.0, 1.0]]
LABEL_AXES = [axis_deg(10, 170), axis_deg(0, 0), axis_deg(-30, 45)]


def hand_image():
    """3 labels (occlusion 0.2, 0.5, 0.9; limit 0.85) and 5 predictions:
    p0 (0.9) finds label 0, 2 mm off; p1 (0.8) finds label 2 (over the limit), 3 mm off;
    p2 (0.7) is far from any fruit; p3 (0.3) finds label 1; p4 (0.6) duplicates label 0."""
    labels = make_labels(LABEL_CENTERS, LABEL_AXES, [0.2, 0.5, 0.9], [True, False, True])
    pred = make_predictions(
        [[0.002, 0, 1], [0.4, 0.003, 1], [1.0, 0, 1], [0.2, 0, 1], [0.0, 0.0, 1.03]],
        [axis_deg(30, -170), axis_deg(0, 0), axis_deg(0, 0), axis_deg(0, 0), axis_deg(0, 0)],
        [0.9, 0.8, 0.7, 0.3, 0.6],
    )
    return pred, labels


def test_pairwise_ious_match_geometry():
    pred, labels = hand_image()
    (iou,) = metrics.pairwise_ious([(pred, labels)])
    expected = np.asarray(
        geometry.iou_3d(
            pred.centers, pred.sizes, pred.rotations, labels.center, labels.size, labels.rotation
        )
    )
    np.testing.assert_allclose(iou, expected, atol=2e-5)
    assert iou[0, 0] == pytest.approx(0.078 / 0.082, rel=1e-12)  # float64
    assert iou[4, 0] == pytest.approx(0.05 / 0.11, rel=1e-12)  # 3 cm off: IoU 0.45 < 0.5


def test_greedy_matching_by_score():
    labels = make_labels([[0, 0, 1]], [axis_deg(0, 0)], [0.1])
    # The lower-scored prediction overlaps better but the first one takes the label.
    pred = make_predictions(
        [[0.01, 0, 1], [0.0, 0, 1]], np.tile(axis_deg(0, 0), (2, 1)), [0.9, 0.5]
    )
    m = metrics.match_image(pred, labels)
    np.testing.assert_array_equal(m.label_of_prediction, [0, -1])
    np.testing.assert_array_equal(m.prediction_of_label, [0])
    assert m.iou[0] == pytest.approx(0.07 / 0.09)
    # IoU exactly at the threshold is not a match (the paper: "above 0.5").
    half = make_predictions([[SIZE / 3, 0, 1]], [axis_deg(0, 0)], [1.0])
    (iou,) = metrics.pairwise_ious([(half, labels)])
    assert iou[0, 0] == pytest.approx(0.5, abs=1e-12)
    m = metrics.match_image(half, labels, iou_threshold=iou[0, 0])
    assert m.label_of_prediction[0] == -1
    assert metrics.match_image(half, labels, iou_threshold=0.45).label_of_prediction[0] == 0


def test_hand_case_detection_metrics():
    out = metrics.evaluate([hand_image()], occlusion_limit=0.85, score_threshold=0.5)
    # Kept (score >= 0.5): p0, p1, p2, p4. Inside labels: 0, 1. TP: p0 only.
    assert out["num_predictions"] == 4 and out["num_labels"] == 2
    assert out["precision"] == pytest.approx(1 / 4)
    assert out["recall"] == pytest.approx(1 / 2)
    assert out["f1"] == pytest.approx(1 / 3)
    # Neutral: p1 found the over-limit label 2, so it is no false positive: precision 2/4.
    assert out["neutral_f1"] == pytest.approx(1 / 2)
    # F1 at each distinct score: 0.9 -> 2/3, 0.8 -> 1/2, 0.7 -> 2/5, 0.6 -> 1/3, 0.3 -> 4/7.
    assert out["best_threshold"] == 0.9
    assert out["best_f1"] == pytest.approx(2 / 3)
    assert out["best_precision"] == 1.0 and out["best_recall"] == pytest.approx(1 / 2)
    # Neutral F1 at each (p1 no false positive): 0.9 -> 2/3, 0.8 -> 2/3, 0.7 -> 4/7,
    # 0.6 -> 1/2, 0.3 -> 3/4: its best threshold is not F1's.
    assert out["best_neutral_threshold"] == 0.3
    assert out["best_neutral_f1"] == pytest.approx(3 / 4)
    assert out["score_threshold"] == 0.5
    low = metrics.evaluate([hand_image()], occlusion_limit=0.85, score_threshold=0.3)
    assert low["f1"] == pytest.approx(4 / 7) and low["recall"] == 1.0
    # All labels inside the limit: p1 becomes a true positive.
    full = metrics.evaluate([hand_image()], occlusion_limit=1.0, score_threshold=0.5)
    assert full["precision"] == pytest.approx(2 / 4) and full["recall"] == pytest.approx(2 / 3)
    assert metrics.evaluate([hand_image()], 0.85)["score_threshold"] == 0.5  # the default


def test_hand_case_pose_errors_and_baselines():
    out = metrics.evaluate(
        [hand_image()], occlusion_limit=0.85, constant_axis=np.array([0.0, 0.0, 1.0])
    )
    # One matched pair inside the limit: p0 (pitch 30, yaw -170) against label 0 (10, 170).
    assert out["position_error_mm"] == pytest.approx(2.0)
    expected = np.degrees(np.arccos(np.dot(axis_deg(30, -170), LABEL_AXES[0])))
    assert out["angle_error_deg"] == pytest.approx(expected)
    assert out["angle_error_median_deg"] == pytest.approx(expected)
    assert out["angle_error_calyx_visible_median_deg"] == pytest.approx(expected)
    assert out["pitch_error_deg"] == pytest.approx(20.0)
    assert out["yaw_error_deg"] == pytest.approx(20.0)  # wraps around: not 340
    zero = np.degrees(np.arccos(np.cos(np.radians(10)) * np.cos(np.radians(170))))
    assert out["zero_axis_angle_error_deg"] == pytest.approx(zero)
    # The axis (0, 0, 1) is pitch -90: 100 degrees from pitch 10.
    assert out["constant_axis_angle_error_deg"] == pytest.approx(100.0)
    assert np.isnan(metrics.evaluate([hand_image()], 0.85)["constant_axis_angle_error_deg"])
    assert out["axis_line_error_deg"] == pytest.approx(expected)  # under 90: the same angle


def test_axis_line_error_ignores_the_calyx_side():
    labels = make_labels(LABEL_CENTERS[:2], [axis_deg(0, 0), axis_deg(0, 0)], [0.1, 0.1])
    # Label 0 found pointing 150 degrees away (a line 30 degrees off), label 1 20 degrees off.
    pred = make_predictions(LABEL_CENTERS[:2], [axis_deg(0, 150), axis_deg(20, 0)], [0.9, 0.9])
    out = metrics.evaluate([(pred, labels)], occlusion_limit=0.85)
    assert out["angle_error_deg"] == pytest.approx((150.0 + 20.0) / 2)
    assert out["axis_line_error_deg"] == pytest.approx((30.0 + 20.0) / 2)


def test_matched_axes():
    records = metrics.image_records([hand_image()] * 2, occlusion_limit=0.85)
    pred, label = metrics.matched_axes(records)
    np.testing.assert_allclose(pred, [axis_deg(30, -170)] * 2)
    np.testing.assert_allclose(label, [LABEL_AXES[0]] * 2)
    assert metrics.matched_axes(records, score_threshold=0.95)[0].shape == (0, 3)
    assert metrics.matched_axes([])[1].shape == (0, 3)


def test_hand_case_occlusion_bins():
    bins = metrics.evaluate([hand_image()], occlusion_limit=0.85)["per_bin"]
    np.testing.assert_array_equal(bins["edges"], metrics.OCCLUSION_BIN_EDGES)
    np.testing.assert_array_equal(bins["num_labels"], [1, 0, 0, 1, 0, 0, 0, 1])
    # Every label counts here (matching against all labels): label 1's detection scores 0.3.
    np.testing.assert_array_equal(np.isnan(bins["recall"]), [0, 1, 1, 0, 1, 1, 1, 0])
    np.testing.assert_allclose(bins["recall"][[0, 3, 7]], [1.0, 0.0, 1.0])
    np.testing.assert_allclose(bins["position_error_mm"][[0, 7]], [2.0, 3.0])
    assert np.isnan(bins["position_error_mm"][3])
    np.testing.assert_allclose(
        bins["angle_error_deg"][7], np.degrees(np.arccos(LABEL_AXES[2][0])), rtol=1e-9
    )


def test_truncation_limit_and_bins():
    pred, labels = hand_image()
    # Label 0 (found by p0) is 60% outside the image, label 1 (found at 0.3 only) 20%.
    labels.truncation = np.array([0.6, 0.2, 0.0])
    paper = metrics.evaluate([(pred, labels)], occlusion_limit=0.85)
    plain = metrics.evaluate([hand_image()], occlusion_limit=0.85)
    _nan_equal(*({k: v for k, v in d.items() if k != "per_truncation"} for d in (paper, plain)))
    cut = metrics.evaluate([(pred, labels)], occlusion_limit=0.85, truncation_limit=0.5)
    # Inside: label 1 only, missed at 0.5; p0 found a label outside the limits: neutral.
    assert cut["num_labels"] == 1 and cut["recall"] == 0.0
    assert cut["precision"] == 0.0 and cut["neutral_f1"] == 0.0
    neutral_precision = 2 / 4  # p0 and p1 found labels over a limit
    assert paper["neutral_f1"] == pytest.approx(
        2 * neutral_precision * 0.5 / (neutral_precision + 0.5)
    )
    assert np.isnan(cut["position_error_mm"])  # no inside label matched
    bins = paper["per_truncation"]
    np.testing.assert_array_equal(bins["edges"], metrics.TRUNCATION_BIN_EDGES)
    np.testing.assert_array_equal(bins["num_labels"], [0, 1, 0, 1])  # the inside labels 0, 1
    np.testing.assert_array_equal(bins["recall"][[1, 3]], [0.0, 1.0])
    assert np.isnan(bins["recall"][[0, 2]]).all()
    # Unknown truncations (NaN) are inside and in no bin.
    labels.truncation = np.array([np.nan, 0.2, 0.0])
    unknown = metrics.evaluate([(pred, labels)], occlusion_limit=0.85, truncation_limit=0.5)
    assert unknown["recall"] == paper["recall"]
    np.testing.assert_array_equal(unknown["per_truncation"]["num_labels"], [0, 1, 0, 0])


def test_records_aggregate_over_images_and_empty_images():
    pred, labels = hand_image()
    empty_pred = make_predictions(np.zeros((0, 3)), np.zeros((0, 3)), [])
    lonely = make_labels([[0, 0, 2]], [axis_deg(0, 0)], [0.1])  # an image with a missed fruit
    images = [(pred, labels), (empty_pred, Labels.empty()), (empty_pred, lonely)]
    records = metrics.image_records(images, occlusion_limit=0.85)
    out = metrics.evaluate_records(records)
    assert out["num_labels"] == 3 and out["num_predictions"] == 4
    assert out["recall"] == pytest.approx(1 / 3)
    assert out["precision"] == pytest.approx(1 / 4)
    _nan_equal(metrics.evaluate(images, occlusion_limit=0.85), out)
    nothing = metrics.evaluate([(empty_pred, Labels.empty())], occlusion_limit=1.0)
    assert np.isnan(nothing["f1"]) and nothing["num_labels"] == 0
    missed = metrics.evaluate([(empty_pred, lonely)], occlusion_limit=1.0)
    assert missed["recall"] == 0.0 and np.isnan(missed["precision"])
    assert missed["best_f1"] == 0.0 and missed["best_recall"] == 0.0
    assert missed["best_neutral_f1"] == 0.0 and np.isnan(missed["best_neutral_threshold"])
    assert np.isnan(missed["best_precision"])


def _nan_equal(a, b):
    """Asserts that the metric dicts a and b agree (NaN equal to NaN)."""
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            for kk in a[k]:
                np.testing.assert_array_equal(a[k][kk], b[k][kk])
        else:
            np.testing.assert_array_equal(a[k], b[k])


def test_predictions_validate_shapes():
    with pytest.raises(ValueError, match="centers"):
        metrics.Predictions(
            np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros(2)
        )
