"""Detection and pose metrics of the paper (Sec. "Label occlusion experiment", "Neutral F1
score", "Dataset size experiment", and the occlusion bins of the results), in numpy.

Per image, predictions are matched to labels greedily by descending score, each to the unmatched
label of highest 3D IoU above the threshold (0.5, strictly above, as in the paper). Two matchings
are made per image: against the labels inside the occlusion limit (occlusion <= limit; the
others are removed from the ground truth), which gives the paper's F1, recall and pose errors,
and against all labels, which gives the neutral precision (a detection of a fruit over the
limit is not a false positive) and the occlusion bins. A truncation limit (1 by default, the
paper's definition) can also keep the fruits mostly outside the image out of the inside labels
(`Labels.truncation`; KITTI's difficulty levels do the same): the occlusion rate counts pixels
inside the image only, so such a fruit reads unoccluded.

`image_records` reduces each image to an `ImageRecord` once (the IoU is the expensive part);
`evaluate_records` computes every metric from records, so bootstrap resampling of images
(experiments.analysis.stats.bootstrap_interval) never recomputes IoU.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from freshnet_jax import geometry
from orchard.dataset import Labels

DEFAULT_SCORE_THRESHOLD = 0.5
# Results, occlusion bins: "Eight bins were created, in steps of 10% from fully occluded.
# Fruits with an occlusion rate of less than 30% were contained in a single bin." The last bin
# is closed: [0.9, 1.0].
OCCLUSION_BIN_EDGES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
# Recall of the inside labels by the fraction of the fruit outside the image (last bin closed).
TRUNCATION_BIN_EDGES = (0.0, 0.1, 0.3, 0.5, 1.0)
_IOU_CHUNK = 1024  # box pairs per call of the IoU kernel (one compilation for any dataset)


@dataclasses.dataclass
class Predictions:
    """One image's D predicted fruits, camera frame (metres).

    Attributes:
      centers: [D, 3] box centres.
      sizes: [D, 3] full extents along the box axes.
      rotations: [D, 3, 3] box axes as columns (first column = fruit axis).
      axes: [D, 3] unit fruit axes (centre -> calyx).
      scores: [D] detection confidences.
    """

    centers: np.ndarray
    sizes: np.ndarray
    rotations: np.ndarray
    axes: np.ndarray
    scores: np.ndarray

    def __post_init__(self):
        self.scores = np.asarray(self.scores, np.float64).reshape(-1)
        d = len(self.scores)
        for name, tail in (("centers", (3,)), ("sizes", (3,)), ("rotations", (3, 3))):
            value = np.asarray(getattr(self, name), np.float64)
            if value.shape != (d, *tail):
                raise ValueError(f"Predictions.{name}: shape {value.shape}, expected {(d, *tail)}")
            setattr(self, name, value)
        axes = np.asarray(self.axes, np.float64)
        if axes.shape != (d, 3):
            raise ValueError(f"Predictions.axes: shape {axes.shape}, expected {(d, 3)}")
        self.axes = axes

    def __len__(self) -> int:
        return len(self.scores)


@dataclasses.dataclass
class Match:
    """Greedy matching of D predictions to L labels.

    Attributes:
      label_of_prediction: [D] int, matched label index or -1.
      prediction_of_label: [L] int, matched prediction index or -1.
      iou: [D] IoU with the matched label (0 where unmatched).
    """

    label_of_prediction: np.ndarray
    prediction_of_label: np.ndarray
    iou: np.ndarray


@dataclasses.dataclass
class ImageRecord:
    """What the metrics need from one image at one occlusion limit (see `image_records`).

    Attributes:
      scores: [D] prediction scores.
      tp: [D] bool, matched to a label inside the limit (matching against those labels only).
      tp_any: [D] bool, matched in the matching against all labels (neutral precision).
      inside_match_score: [Li] per label inside the limit, the score of its prediction (-inf
        where unmatched), so recall at a threshold t is mean(inside_match_score >= t).
      inside_truncation: [Li] those labels' truncation (NaN where unknown).
      pair_score, pair_pred_center, pair_label_center, pair_pred_axis, pair_label_axis,
      pair_label_pitch, pair_label_yaw, pair_calyx_visible: [T, ...] the T matches to labels
        inside the limit (pose errors).
      label_occlusion, label_match_score, label_position_error, label_angle_error: [L] every
        label in the matching against all labels (occlusion bins); errors NaN where unmatched.
    """

    scores: np.ndarray
    tp: np.ndarray
    tp_any: np.ndarray
    inside_match_score: np.ndarray
    inside_truncation: np.ndarray
    pair_score: np.ndarray
    pair_pred_center: np.ndarray
    pair_label_center: np.ndarray
    pair_pred_axis: np.ndarray
    pair_label_axis: np.ndarray
    pair_label_pitch: np.ndarray
    pair_label_yaw: np.ndarray
    pair_calyx_visible: np.ndarray
    label_occlusion: np.ndarray
    label_match_score: np.ndarray
    label_position_error: np.ndarray
    label_angle_error: np.ndarray


def pairwise_ious(images: list[tuple[Predictions, Labels]]) -> list[np.ndarray]:
    """Exact 3D IoU [D, L] of every image's predictions and labels (float64).

    Only pairs whose bounding spheres meet are clipped, all images together, in fixed chunks of
    the jitted kernel (one compilation whatever the images' sizes).
    """
    out, where, pairs = [], [], []
    for k, (pred, labels) in enumerate(images):
        centers = np.asarray(labels.center, np.float64).reshape(-1, 3)
        sizes = np.asarray(labels.size, np.float64).reshape(-1, 3)
        rotations = np.asarray(labels.rotation, np.float64).reshape(-1, 3, 3)
        out.append(np.zeros((len(pred), len(centers))))
        radius_p = 0.5 * np.linalg.norm(pred.sizes, axis=-1)
        radius_l = 0.5 * np.linalg.norm(sizes, axis=-1)
        dist = np.linalg.norm(pred.centers[:, None] - centers[None], axis=-1)
        i, j = np.nonzero(dist <= radius_p[:, None] + radius_l[None])
        where += [(k, a, b) for a, b in zip(i, j, strict=True)]
        pairs.append(
            (pred.centers[i], pred.sizes[i], pred.rotations[i], centers[j], sizes[j], rotations[j])
        )
    if not where:
        return out
    arrays = [np.concatenate(parts) for parts in zip(*pairs, strict=True)]
    n = len(where)
    padded = -(-n // _IOU_CHUNK) * _IOU_CHUNK
    arrays = [np.concatenate([a, np.repeat(a[:1], padded - n, axis=0)]) for a in arrays]
    values = []
    with jax.enable_x64(True):
        for start in range(0, padded, _IOU_CHUNK):
            chunk = [a[start : start + _IOU_CHUNK] for a in arrays]
            values.append(np.asarray(geometry.paired_iou_3d(*chunk)))
    values = np.concatenate(values)[:n]
    for (k, a, b), v in zip(where, values, strict=True):
        out[k][a, b] = v
    return out


def match_image(
    pred: Predictions, labels: Labels, iou_threshold: float = 0.5, iou: np.ndarray | None = None
) -> Match:
    """Greedy matching by descending score: each prediction takes the unmatched label of highest
    IoU > iou_threshold (detection-AP practice; the paper's TP rule). iou: [D, L] precomputed
    (`pairwise_ious`) or None."""
    if iou is None:
        iou = pairwise_ious([(pred, labels)])[0]
    d, n_labels = iou.shape
    label_of = np.full(d, -1)
    pred_of = np.full(n_labels, -1)
    matched_iou = np.zeros(d)
    for p in np.argsort(-pred.scores, kind="stable") if n_labels else ():
        candidates = np.where(pred_of < 0, iou[p], -np.inf)
        best = int(np.argmax(candidates))
        if candidates[best] > iou_threshold:
            label_of[p], pred_of[best], matched_iou[p] = best, p, candidates[best]
    return Match(label_of, pred_of, matched_iou)


def _match_scores(match: Match, scores: np.ndarray) -> np.ndarray:
    """[L] score of each label's prediction, -inf where unmatched."""
    m = match.prediction_of_label
    if len(scores) == 0:
        return np.full(len(m), -np.inf)
    return np.where(m >= 0, scores[np.maximum(m, 0)], -np.inf)


def image_record(
    pred: Predictions,
    labels: Labels,
    occlusion_limit: float,
    iou_threshold: float = 0.5,
    iou: np.ndarray | None = None,
    truncation_limit: float = 1.0,
) -> ImageRecord:
    """One image's `ImageRecord` at an occlusion limit (labels with occlusion <= limit and
    truncation <= truncation_limit, or unknown, are inside). iou: [D, L] against all labels,
    precomputed or None."""
    if iou is None:
        iou = pairwise_ious([(pred, labels)])[0]
    truncation = np.asarray(labels.truncation, np.float64)
    inside = (np.asarray(labels.occlusion) <= occlusion_limit) & ~(truncation > truncation_limit)
    ins = np.nonzero(inside)[0]
    match_in = match_image(pred, labels.select(ins), iou_threshold, iou[:, ins])
    match_all = match_image(pred, labels, iou_threshold, iou)
    p_idx = np.nonzero(match_in.label_of_prediction >= 0)[0]
    l_idx = ins[match_in.label_of_prediction[p_idx]]
    center = np.asarray(labels.center, np.float64).reshape(-1, 3)
    axis = np.asarray(labels.axis, np.float64).reshape(-1, 3)
    has = match_all.prediction_of_label >= 0
    position = angle = np.zeros(len(labels))
    if len(pred):
        sel = np.maximum(match_all.prediction_of_label, 0)
        position = np.linalg.norm(pred.centers[sel] - center, axis=-1)
        angle = geometry.angle_between(pred.axes[sel], axis)
    return ImageRecord(
        scores=pred.scores,
        tp=match_in.label_of_prediction >= 0,
        tp_any=match_all.label_of_prediction >= 0,
        inside_match_score=_match_scores(match_in, pred.scores),
        inside_truncation=truncation[ins],
        pair_score=pred.scores[p_idx],
        pair_pred_center=pred.centers[p_idx],
        pair_label_center=center[l_idx],
        pair_pred_axis=pred.axes[p_idx],
        pair_label_axis=axis[l_idx],
        pair_label_pitch=np.asarray(labels.pitch, np.float64)[l_idx],
        pair_label_yaw=np.asarray(labels.yaw, np.float64)[l_idx],
        pair_calyx_visible=np.asarray(labels.calyx_visible, bool)[l_idx],
        label_occlusion=np.asarray(labels.occlusion, np.float64),
        label_match_score=_match_scores(match_all, pred.scores),
        label_position_error=np.where(has, position, np.nan),
        label_angle_error=np.where(has, angle, np.nan),
    )


def image_records(
    images: list[tuple[Predictions, Labels]],
    occlusion_limit: float,
    iou_threshold: float = 0.5,
    ious: list[np.ndarray] | None = None,
    truncation_limit: float = 1.0,
) -> list[ImageRecord]:
    """`image_record` of every image; ious from `pairwise_ious(images)` (computed if None) can
    be shared between occlusion and truncation limits."""
    ious = pairwise_ious(images) if ious is None else ious
    return [
        image_record(p, lab, occlusion_limit, iou_threshold, iou, truncation_limit)
        for (p, lab), iou in zip(images, ious, strict=True)
    ]


def _ratio(num, den):
    return float(num) / float(den) if den > 0 else float("nan")


def _f1(precision, recall):
    """Harmonic mean; with no predictions (precision NaN) or no labels (recall NaN) there is no
    true positive, so F1 = 2TP / (2TP + FP + FN) is 0, and NaN only when both are empty."""
    if np.isnan(precision) and np.isnan(recall):
        return float("nan")
    if np.isnan(precision) or np.isnan(recall):
        return 0.0
    return 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


def _mean(x):
    return float(np.mean(x)) if len(x) else float("nan")


def _median(x):
    return float(np.median(x)) if len(x) else float("nan")


def _best_threshold(scores, tp, tp_any, num_labels: int) -> dict:
    """The score thresholds (each one of the distinct scores) that maximise F1 and neutral F1.

    scores, tp, tp_any: [D] every prediction's score, whether it matched a label inside the
    limit, and whether it matched any label (neutral precision); num_labels: the inside labels.
    -> {best_threshold, best_f1, best_precision, best_recall} (F1's maximum and its precision
    and recall) and {best_neutral_threshold, best_neutral_f1} (neutral F1's; the higher
    threshold on ties)."""
    if len(scores) == 0:
        zero = 0.0 if num_labels else float("nan")
        return dict(best_threshold=float("nan"), best_f1=zero, best_precision=float("nan"),
                    best_recall=zero, best_neutral_threshold=float("nan"),
                    best_neutral_f1=zero)  # fmt: skip
    order = np.argsort(-scores, kind="stable")
    s, cum_tp, cum_any = scores[order], np.cumsum(tp[order]), np.cumsum(tp_any[order])
    last = np.r_[s[1:] != s[:-1], True]  # the last prediction of each group of equal scores
    kept, cum_tp, cum_any = np.arange(1, len(s) + 1)[last], cum_tp[last], cum_any[last]
    f1 = 2.0 * cum_tp / (kept + num_labels)
    best = int(np.argmax(f1))
    # 2 P R / (P + R) with P = cum_any / kept, R = cum_tp / L; 0 where both are 0.
    neutral = 2.0 * cum_any * cum_tp / np.maximum(cum_any * num_labels + cum_tp * kept, 1)
    best_neutral = int(np.argmax(neutral))
    return dict(best_threshold=float(s[last][best]), best_f1=float(f1[best]),
                best_precision=_ratio(int(cum_tp[best]), int(kept[best])),
                best_recall=_ratio(int(cum_tp[best]), num_labels),
                best_neutral_threshold=float(s[last][best_neutral]),
                best_neutral_f1=float(neutral[best_neutral]))  # fmt: skip


def evaluate_records(
    records: list[ImageRecord],
    score_threshold: float | None = None,
    constant_axis: np.ndarray | None = None,
) -> dict:
    """Every metric from image records (see the module docstring and `evaluate`)."""
    t = DEFAULT_SCORE_THRESHOLD if score_threshold is None else float(score_threshold)

    def cat(name, shape=()):
        parts = [getattr(r, name) for r in records]
        return np.concatenate(parts) if parts else np.zeros((0, *shape))

    scores, tp, tp_any = cat("scores"), cat("tp").astype(bool), cat("tp_any").astype(bool)
    inside_score = cat("inside_match_score")
    keep = scores >= t
    num_labels, num_pred = len(inside_score), int(keep.sum())
    num_tp = int((inside_score >= t).sum())
    precision, recall = _ratio(num_tp, num_pred), _ratio(num_tp, num_labels)
    neutral_precision = _ratio(int((tp_any & keep).sum()), num_pred)

    pair_keep = cat("pair_score") >= t
    label_axis = cat("pair_label_axis", (3,))[pair_keep]
    pred_axis = cat("pair_pred_axis", (3,))[pair_keep]
    offset = cat("pair_pred_center", (3,))[pair_keep] - cat("pair_label_center", (3,))[pair_keep]
    angle = geometry.angle_between(pred_axis, label_axis)
    pitch, yaw = geometry.pitch_yaw_from_axis(pred_axis)
    pitch_err = np.abs(
        geometry.wrap_degrees(np.degrees(pitch - cat("pair_label_pitch")[pair_keep]))
    )
    yaw_err = np.abs(geometry.wrap_degrees(np.degrees(yaw - cat("pair_label_yaw")[pair_keep])))
    zero = geometry.angle_between(np.array([1.0, 0.0, 0.0]), label_axis)
    constant = (
        np.full(len(label_axis), np.nan)
        if constant_axis is None
        else geometry.angle_between(np.asarray(constant_axis, np.float64), label_axis)
    )
    calyx = cat("pair_calyx_visible").astype(bool)[pair_keep]
    return {
        "f1": _f1(precision, recall),
        "neutral_f1": _f1(neutral_precision, recall),
        "precision": precision,
        "recall": recall,
        "position_error_mm": 1000.0 * _mean(np.linalg.norm(offset, axis=-1)),
        "angle_error_deg": _mean(angle),
        "angle_error_median_deg": _median(angle),
        "pitch_error_deg": _mean(pitch_err),
        "yaw_error_deg": _mean(yaw_err),
        "zero_axis_angle_error_deg": _mean(zero),
        "constant_axis_angle_error_deg": _mean(constant),
        "angle_error_calyx_visible_median_deg": _median(angle[calyx]),
        "axis_line_error_deg": _mean(np.minimum(angle, 180.0 - angle)),
        "num_labels": num_labels,
        "num_predictions": num_pred,
        "score_threshold": t,
        **_best_threshold(scores, tp, tp_any, num_labels),
        "per_bin": _per_bin(records, t, cat),
        "per_truncation": _per_truncation(inside_score >= t, cat("inside_truncation")),
    }


def matched_axes(
    records: list[ImageRecord], score_threshold: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(predicted [T, 3], label [T, 3]) fruit axes of the matches to labels inside the limit
    with score >= threshold (None: DEFAULT_SCORE_THRESHOLD), e.g. for orientation histograms."""
    t = DEFAULT_SCORE_THRESHOLD if score_threshold is None else float(score_threshold)
    keep = [r.pair_score >= t for r in records]
    pred = [r.pair_pred_axis[k] for r, k in zip(records, keep, strict=True)]
    label = [r.pair_label_axis[k] for r, k in zip(records, keep, strict=True)]
    return np.concatenate(pred or [np.zeros((0, 3))]), np.concatenate(label or [np.zeros((0, 3))])


def _per_bin(records, t, cat) -> dict:
    """Recall, position and angle errors of all labels (matching against all labels) in the
    paper's eight occlusion bins, [e_i, e_i+1) and the last one closed."""
    occlusion = cat("label_occlusion")
    found = cat("label_match_score") >= t
    position, angle = cat("label_position_error"), cat("label_angle_error")
    edges = np.asarray(OCCLUSION_BIN_EDGES)
    which = np.clip(np.searchsorted(edges, occlusion, side="right") - 1, 0, len(edges) - 2)
    out = {k: np.full(len(edges) - 1, np.nan) for k in ("recall", "position_error_mm")}
    out["angle_error_deg"] = np.full(len(edges) - 1, np.nan)
    out["num_labels"] = np.bincount(which, minlength=len(edges) - 1)
    for b in range(len(edges) - 1):
        in_bin = which == b
        if in_bin.any():
            out["recall"][b] = found[in_bin].mean()
        hit = in_bin & found
        out["position_error_mm"][b] = 1000.0 * _mean(position[hit])
        out["angle_error_deg"][b] = _mean(angle[hit])
    out["edges"] = edges
    return out


def _per_truncation(found: np.ndarray, truncation: np.ndarray) -> dict:
    """Recall of the inside labels (found [Li] bool) by truncation [Li] in
    TRUNCATION_BIN_EDGES' bins, [e_i, e_i+1) and the last one closed; NaN truncations in none."""
    edges = np.asarray(TRUNCATION_BIN_EDGES)
    known = ~np.isnan(truncation)
    which = np.clip(np.searchsorted(edges, truncation[known], side="right") - 1, 0, len(edges) - 2)
    count = np.bincount(which, minlength=len(edges) - 1)
    hits = np.bincount(which, weights=found[known], minlength=len(edges) - 1)
    return {"recall": np.where(count > 0, hits / np.maximum(count, 1), np.nan),
            "num_labels": count, "edges": edges}  # fmt: skip


def evaluate(
    images: list[tuple[Predictions, Labels]],
    occlusion_limit: float,
    score_threshold: float | None = None,
    constant_axis: np.ndarray | None = None,
    iou_threshold: float = 0.5,
    truncation_limit: float = 1.0,
) -> dict:
    """The paper's metrics over images at an occlusion limit.

    images: (predictions, labels) per image, camera frame. occlusion_limit: labels with
    occlusion <= limit are the ground truth of F1, recall and pose errors. score_threshold:
    predictions with score >= it count (None: DEFAULT_SCORE_THRESHOLD = 0.5). constant_axis:
    [3] the baseline axis predicted for every matched fruit (e.g. the mean training axis).
    truncation_limit: labels with truncation above it are left out of the ground truth like
    those over the occlusion limit (1: none, the paper's definition).

    Returns a dict: f1, neutral_f1, precision, recall (the inside labels), position_error_mm,
    angle_error_deg (mean) and angle_error_median_deg, pitch_error_deg, yaw_error_deg (wrapped),
    zero_axis_angle_error_deg (axis (1, 0, 0), i.e. pitch = yaw = 0), constant_axis_angle_error_deg
    (NaN without constant_axis), angle_error_calyx_visible_median_deg, axis_line_error_deg
    (mean angle between the predicted and true axis lines, the calyx's side ignored: what the
    symmetric axis loss 'abs_cos' can learn; at most 90), num_labels,
    num_predictions, score_threshold, best_threshold (the score maximising F1) and the
    best_f1, best_precision and best_recall there, best_neutral_threshold (the score maximising
    neutral F1, the one training tunes) and the best_neutral_f1 there,
    per_bin (dict of [8] arrays: recall, position_error_mm, angle_error_deg, num_labels; edges
    [9]), per_truncation (recall and num_labels of the inside labels by truncation, [4];
    edges [5]). Pose errors are over the matches to inside labels with score >= threshold;
    ratios with an empty denominator are NaN.
    """
    records = image_records(
        images, occlusion_limit, iou_threshold, truncation_limit=truncation_limit
    )
    return evaluate_records(records, score_threshold, constant_axis)
