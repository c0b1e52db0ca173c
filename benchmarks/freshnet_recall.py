"""Where a trained FreshNet misses fruits: recall by occlusion, detection locations, truncation.

    python -m benchmarks.freshnet_recall --workdir=DIR --dataset=PATH [--split=test] \
        [--member=0] [--truncation-limits=1,0.5] [--variant=default] [--set key=value ...]

For every label of the split inside the test occlusion limit: its best 3D IoU with the member's
detections (its best checkpoint, at the score threshold in its eval/test_metrics.json), how
many of the first stage's detection locations (the first `num_locations` points of the
loader's cloud: model.sa_centers[0], or all of them at detection level 0) lie inside its box
grown by --margin-m on every side, and its truncation (the fraction of the fruit outside the
image, `Labels.truncation`). Prints recall at IoU 0.5 per occlusion bin, split by that count
and by truncation, then the detection metrics (neutral F1, precision, recall) with the labels
over each truncation limit left out of the ground truth (1: the paper's definition). The
config is the one `benchmarks.freshnet` recorded in the workdir (benchmark_settings.json), with
--set on top (e.g. post.nms_iou=0.3 to evaluate other decoding); a workdir without it (trained
otherwise) takes --variant and --set, which must then repeat the training run's.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
from absl import logging

from benchmarks import RUN_SETTINGS, add_set_argument, freshnet_config, load_settings
from freshnet_jax import data, metrics, train
from freshnet_jax.train_state import restore_best_variables
from gsplat_jax import pointcloud
from orchard.dataset import read_dataset

# Table columns: (heading, lo, hi), the labels with lo <= value < hi.
COUNT_GROUPS = (("0 locations", 0, 1), ("1", 1, 2), ("2-3", 2, 4), ("4 or more", 4, np.inf))
TRUNCATION_GROUPS = (("cut <10%", 0.0, 0.1), ("10-50%", 0.1, 0.5), ("50% or more", 0.5, np.inf))


def locations_in_boxes(points, valid, num_locations: int, centers, sizes, rotations, margin: float):
    """How many detection locations lie in each box.

    points: [P, 3], valid: [P] bool (one sample's cloud; locations are its first
    num_locations points); centers, sizes: [M, 3]; rotations: [M, 3, 3] (columns: the box axes in
    the points' frame); margin: metres added to every half size. -> [M] int.
    """
    loc = np.asarray(points)[:num_locations][np.asarray(valid, bool)[:num_locations]]
    return np.array(
        [pointcloud.in_box(loc, c, s + 2 * margin, r).sum()
         for c, s, r in zip(centers, np.asarray(sizes), rotations, strict=True)],
        dtype=np.int64,
    )  # fmt: skip


def num_locations(config) -> int:
    """How many of a sample's points are detection locations (`data.detection_level`)."""
    return ([config.data.num_points] + list(config.model.sa_centers))[data.detection_level(config)]


def label_rows(config, dataset, split: str, images, ious, threshold: float, margin: float):
    """[L, 4] rows (occlusion, locations in the box, best IoU at `threshold`, truncation) of the
    split's labels inside config.test_occlusion_limit. images: `train.predict`'s (predictions,
    labels) per sample of the split, ious: their `metrics.pairwise_ious`. The clouds are the
    ones the detections came from: the loader's batches, in split order (its cache holds them
    from the prediction)."""
    clouds = (
        (b.points[i, :, :3], b.point_valid[i])
        for b in data.batches(dataset, split, config, seed=config.seed, augment=False,
                              shuffle=False, drop_remainder=False)
        for i in range(b.points.shape[0])
    )  # fmt: skip
    rows = []
    for (points, valid), (pred, lab), iou in zip(clouds, images, ious, strict=True):
        occ = np.asarray(lab.occlusion)
        inside = occ <= config.test_occlusion_limit
        if not inside.any():
            continue
        keep = pred.scores >= threshold
        best = iou[keep].max(axis=0) if keep.any() else np.zeros(len(occ))
        counts = locations_in_boxes(
            points, valid, num_locations(config),
            np.asarray(lab.center), np.asarray(lab.size), np.asarray(lab.rotation), margin,
        )  # fmt: skip
        cut = np.asarray(lab.truncation)
        rows += list(zip(occ[inside], counts[inside], best[inside], cut[inside], strict=True))
    return np.asarray(rows, np.float64).reshape(-1, 4)


def candidate_rows(images, ious, threshold: float, limit: float) -> np.ndarray:
    """[L, 2] rows (best IoU of any candidate, best IoU of the candidates scoring at least
    `threshold`) of the labels inside `limit`, in the order of `label_rows`. images:
    `train.predict(..., nms=False)`'s (candidates, labels) per sample, ious: their
    `metrics.pairwise_ious`."""
    rows = []
    for (pred, lab), iou in zip(images, ious, strict=True):
        inside = np.asarray(lab.occlusion) <= limit
        if not inside.any():
            continue
        best = iou.max(axis=0, initial=0.0)
        scored = np.where((pred.scores >= threshold)[:, None], iou, 0.0).max(axis=0, initial=0.0)
        rows += list(zip(best[inside], scored[inside], strict=True))
    return np.asarray(rows, np.float64).reshape(-1, 2)


def _occlusion_bins(occlusion, limit: float):
    """(name, mask) of each occlusion bin 0-20%, 20-50%, 50-70%, 70%-limit (limit included)."""
    edges = [0.0, 0.2, 0.5, 0.7, limit]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        upper = occlusion <= hi if hi == limit else occlusion < hi
        yield f"{lo:.0%}-{hi:.0%}", (occlusion >= lo) & upper


def decoding_table(rows, cand, limit: float) -> list[str]:
    """Lines of, per occlusion bin: labels, recall at IoU 0.5 (rows: `label_rows`), and the
    share with a candidate at IoU > 0.5 at any score and scoring at least the threshold (cand:
    `candidate_rows`, the same labels)."""
    if len(rows) != len(cand):
        raise ValueError(f"{len(rows)} label rows but {len(cand)} candidate rows")
    head = ("labels", "recall", "any score", "above threshold")
    lines = [f"{'occlusion':12s} " + " ".join(f"{h:>15s}" for h in head)]
    groups = list(_occlusion_bins(rows[:, 0], limit)) + [("all", np.ones(len(rows), bool))]
    for name, m in groups:
        shares = [np.mean(x[m] > 0.5) if m.any() else float("nan")
                  for x in (rows[:, 2], cand[:, 0], cand[:, 1])]  # fmt: skip
        lines.append(f"{name:12s} {int(m.sum()):15d} " + " ".join(f"{v:15.3f}" for v in shares))
    return lines


def recall_table(rows, limit: float, column: int = 1, groups=COUNT_GROUPS) -> list[str]:
    """Lines of recall at IoU 0.5 per occlusion bin, split by rows[:, column] into `groups`
    (n in brackets): column 1 with COUNT_GROUPS, 3 with TRUNCATION_GROUPS."""
    lines = [
        f"{'occlusion':12s} {'labels':>6s} {'recall':>6s}  "
        + "  ".join(f"{h:>12s}" for h, _, _ in groups)
    ]
    for name, m in _occlusion_bins(rows[:, 0], limit):
        cells = []
        for _, a, b in groups:
            q = m & (rows[:, column] >= a) & (rows[:, column] < b)
            rec = np.mean(rows[q, 2] > 0.5) if q.any() else float("nan")
            cells.append(f"{rec:.2f} ({int(q.sum())})".rjust(12))
        rec = np.mean(rows[m, 2] > 0.5) if m.any() else float("nan")
        lines.append(f"{name:12s} {int(m.sum()):6d} {rec:6.2f}  " + "  ".join(cells))
    lines.append(f"{'all':12s} {len(rows):6d} {np.mean(rows[:, 2] > 0.5):6.3f}")
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, help="a finished FreshNet training run")
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--member", type=int, default=0)
    parser.add_argument("--margin-m", type=float, default=0.005)
    parser.add_argument("--truncation-limits", default="1,0.5", help="comma-separated")
    parser.add_argument("--variant", default=None, choices=("default", "smoke", "paper"),
                        help="only for a workdir without benchmark settings")  # fmt: skip
    add_set_argument(parser, "evaluation config")
    args = parser.parse_args()
    logging.set_verbosity(logging.WARNING)
    settings = load_settings(args.workdir)
    if settings is None:
        print(f"{args.workdir}: no {RUN_SETTINGS} (not trained by benchmarks.freshnet): the "
              "config is --variant's with --set; they must repeat the training run's")  # fmt: skip
        settings = dict(variant=args.variant or "default", set=list(args.set))
    elif args.variant is not None and args.variant != settings["variant"]:
        raise SystemExit(f"{args.workdir}: trained with variant {settings['variant']!r}, "
                         f"not {args.variant!r}")  # fmt: skip
    else:  # the training run's settings, then --set on top (evaluation overrides)
        settings = dict(settings, set=list(settings.get("set", [])) + list(args.set))
    config = freshnet_config(settings)
    config.dataset = args.dataset
    members = restore_best_variables(args.workdir)
    if not 0 <= args.member < len(members):
        raise SystemExit(f"{args.workdir}: --member {args.member} of {len(members)} members")
    sub = "" if len(members) == 1 else f"member_{args.member}"
    path = os.path.join(args.workdir, "eval", sub, "test_metrics.json")
    if not os.path.exists(path):
        raise SystemExit(f"{path}: missing (the run has not finished)")
    with open(path) as f:
        threshold = float(json.load(f)["score_threshold"])
    dataset = read_dataset(args.dataset)
    images = train.predict(members[args.member], config, dataset, args.split)
    ious = metrics.pairwise_ious(images)
    rows = label_rows(config, dataset, args.split, images, ious, threshold, args.margin_m)
    limit, n = config.test_occlusion_limit, num_locations(config)
    print(f"{args.workdir} member {args.member}, {args.split} split, score threshold "
          f"{threshold:.3f}, labels up to {limit:.0%} occlusion, {n} locations, box margin "
          f"{args.margin_m * 1000:.0f} mm")  # fmt: skip
    print("\n".join(recall_table(rows, limit)))
    print("\nby the fraction of the fruit outside the image:")
    print("\n".join(recall_table(rows, limit, 3, TRUNCATION_GROUPS)))
    candidates = train.predict(members[args.member], config, dataset, args.split, nms=False)
    cand = candidate_rows(candidates, metrics.pairwise_ious(candidates), threshold, limit)
    pc = config.post
    print(f"\nlabels a candidate before NMS (up to {pc.pre_nms_topk} a sample of first-stage "
          f"score >= {pc.score_threshold:g}) overlaps at IoU > 0.5:")  # fmt: skip
    print("\n".join(decoding_table(rows, cand, limit)))
    for t in (float(x) for x in args.truncation_limits.split(",")):
        records = metrics.image_records(images, limit, ious=ious, truncation_limit=t)
        m = metrics.evaluate_records(records, threshold)
        print(
            f"truncation limit {t:g}: neutral F1 {m['neutral_f1']:.3f}, precision "
            f"{m['precision']:.3f}, recall {m['recall']:.3f}, {m['num_labels']} labels"
        )


if __name__ == "__main__":
    main()
