"""FreshNet losses: TR3D-style assignment, focal objectness, DIoU boxes, stem-direction axis loss.

Assignment (TR3D): each included fruit is assigned to its k nearest valid locations (here also
within `assign_radius_m`, so that a fruit without points nearby takes no far location); a
location chosen by several fruits takes the nearest. With `assign_inside_box`, a fruit takes
only its nearest locations inside its box (grown by `assign_box_margin_m`), the k nearest of all
only when none is inside: an occluded fruit's nearest locations are otherwise half on its
occluders. The occlusion limit is a mask, so one batch
serves models trained with different limits: fruits with gt_valid & occlusion <= limit are
positives; locations that would belong to a fruit over the limit are left out of the
objectness loss (`ignore_excluded`), neither positive nor background.

Box loss: DIoU of the predicted box given the true box's orientation, i.e. the centre
difference expressed in the true box's frame and the sizes along the same axes; orientation is
learnt by the axis loss alone: 1 - cos(predicted, true axis), or 1 - |cos| when the stem
direction is treated as symmetric (config.loss.axis_loss = 'abs_cos').

Second stage (model.refine.enabled): the refined boxes at the proposals (`refine_proposals`,
the first max_proposals labels' centres moved at random) take the same DIoU and axis losses
against the labels they were drawn from, over those inside the occlusion limit. The refiner's
quality logit, at those proposals and at the first stage's candidates the model appends, takes
binary cross-entropy against a soft target (IoU-aware scoring, as in VarifocalNet): the IoU of
the refined box with the valid label nearest its centre (given that label's orientation, no
gradient); boxes overlapping a label over the occlusion limit are left out. With
model.refine.calyx_keypoint, the calyx point the refiner finds takes an L1 loss against the
label's calyx where it shows, and its visibility logit a cross-entropy (`calyx_terms`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def sigmoid_focal_loss(logits, targets, alpha: float, gamma: float):
    """Elementwise focal loss (Lin et al. 2017). logits, targets ([...], targets in {0, 1})
    -> [...]."""
    p = jax.nn.sigmoid(logits)
    ce = jnp.maximum(logits, 0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return alpha_t * (1 - p_t) ** gamma * ce


def aligned_iou(offset, size_a, size_b):
    """IoU of two boxes with the same orientation. offset: [..., 3] centre of a minus centre of
    b in the boxes' frame; size_a, size_b: [..., 3] full extents -> [...]."""
    lo = jnp.maximum(offset - size_a / 2, -size_b / 2)
    hi = jnp.minimum(offset + size_a / 2, size_b / 2)
    inter = jnp.prod(jnp.maximum(hi - lo, 0.0), axis=-1)
    union = jnp.prod(size_a, -1) + jnp.prod(size_b, -1) - inter
    return inter / jnp.maximum(union, 1e-12)


def aligned_diou_loss(offset, size_a, size_b):
    """DIoU loss of two boxes with the same orientation (arguments of `aligned_iou`) -> [...]
    1 - IoU + |offset|^2 / (diagonal of the enclosing box)^2."""
    iou = aligned_iou(offset, size_a, size_b)
    enc = jnp.maximum(offset + size_a / 2, size_b / 2) - jnp.minimum(
        offset - size_a / 2, -size_b / 2
    )
    return 1.0 - iou + jnp.sum(offset**2, -1) / jnp.maximum(jnp.sum(enc**2, -1), 1e-12)


def axis_loss(pred, true, kind: str):
    """pred, true: [..., 3] unit vectors -> [...]: 1 - cos ('cos') or 1 - |cos| ('abs_cos')."""
    cos = jnp.sum(pred * true, axis=-1)
    if kind == "cos":
        return 1.0 - cos
    if kind == "abs_cos":
        return 1.0 - jnp.abs(cos)
    raise ValueError(f"loss.axis_loss must be 'cos' or 'abs_cos', got {kind!r}")


def inside_boxes(locations, gt_center, gt_rotation, gt_size, margin: float):
    """One sample: [M, Q] bool, location q (locations [Q, 3]) inside box m (gt_center [M, 3],
    gt_rotation [M, 3, 3] axes as columns, gt_size [M, 3] full extents) grown by `margin` m."""
    local = jnp.einsum("mji,mqj->mqi", gt_rotation, locations[None] - gt_center[:, None])
    return jnp.all(jnp.abs(local) <= gt_size[:, None] / 2 + margin, axis=-1)


def assign(locations, location_valid, gt_center, gt_mask, k: int, radius: float, inside=None):
    """One sample. locations: [Q, 3], location_valid: [Q], gt_center: [M, 3], gt_mask: [M]
    -> (target [Q] int32 index into M (meaningful where positive), positive [Q] bool).

    inside: optional [M, Q] bool (`inside_boxes`): a fruit then takes only its k nearest
    locations inside its box, and the k nearest of all (TR3D) only when none is inside."""
    d2 = jnp.sum((gt_center[:, None, :] - locations[None, :, :]) ** 2, axis=-1)  # [M, Q]
    d2 = jnp.where(gt_mask[:, None] & location_valid[None, :], d2, jnp.inf)
    pick = d2
    if inside is not None:
        inside = inside & jnp.isfinite(d2)
        pick = jnp.where(inside | ~jnp.any(inside, axis=1, keepdims=True), d2, jnp.inf)
    neg, nearest = jax.lax.top_k(-pick, k)  # [M, k]
    within = (-neg <= radius**2) & gt_mask[:, None]
    m = jnp.arange(gt_center.shape[0])[:, None]
    chosen = jnp.zeros(d2.shape, bool).at[m, nearest].set(within)
    target = jnp.argmin(jnp.where(chosen, d2, jnp.inf), axis=0).astype(jnp.int32)
    return target, jnp.any(chosen, axis=0)


def _take(x, idx):
    return jax.vmap(lambda a, i: a[i])(x, idx)


def refine_proposals(batch, key, config):
    """[B, R, 3] training proposals of the refiner: the first R = min(model.refine.max_proposals,
    M) label centres plus N(0, proposal_noise_m) per coordinate (padding slots included: the
    box and axis losses mask them; the quality loss takes them as boxes on no fruit)."""
    rc = config.model.refine
    centers = batch.gt_center[:, : rc.max_proposals]
    return centers + rc.proposal_noise_m * jax.random.normal(key, centers.shape)


def _offset_in_box(center, box_center, box_rotation):
    """center - box_center ([..., 3]) in the frame of the box's axes (box_rotation [..., 3, 3],
    columns) -> [..., 3]: the offset `aligned_iou` and `aligned_diou_loss` take."""
    return jnp.einsum("...ji,...j->...i", box_rotation, center - box_center)


def quality_targets(refined, batch, include):
    """Soft targets of the refiner's quality logits. refined: model.Refined [B, R]; include:
    [B, M] labels inside the occlusion limit -> (target [B, R] in [0, 1], mask [B, R] bool): the
    aligned IoU of each refined box with the valid label nearest its centre (0 without one),
    masked out where the box overlaps that label and the label is over the limit."""
    gt_valid = batch.gt_valid.astype(bool)
    d2 = jnp.sum((refined.centers[:, :, None] - batch.gt_center[:, None]) ** 2, -1)  # [B, R, M]
    j = jnp.argmin(jnp.where(gt_valid[:, None], d2, jnp.inf), axis=-1)  # [B, R]
    rot, center, size = (_take(x, j) for x in (batch.gt_rotation, batch.gt_center, batch.gt_size))
    delta = _offset_in_box(refined.centers, center, rot)
    iou = aligned_iou(delta, jnp.exp(refined.log_size), size)
    target = jax.lax.stop_gradient(jnp.where(_take(gt_valid, j), iou, 0.0))
    return target, (target == 0) | _take(include, j)


def _box_terms(center, log_size, axis, gt, mask, kind: str):
    """(box loss, axis loss, centre error m, axis error deg) of predicted boxes (center, log
    size, axis [..., 3]) against their labels gt = (center, rotation, size, axis), averaged
    over `mask` [...] (divided by max(count, 1))."""
    gt_center, gt_rotation, gt_size, gt_axis = gt
    norm = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
    mean = lambda x: jnp.sum(jnp.where(mask, x, 0.0)) / norm  # noqa: E731
    delta = _offset_in_box(center, gt_center, gt_rotation)
    diou = aligned_diou_loss(delta, jnp.exp(log_size), gt_size)
    cos = jnp.clip(jnp.sum(axis * gt_axis, -1), -1.0, 1.0)
    return (
        mean(diou),
        mean(axis_loss(axis, gt_axis, kind)),
        mean(jnp.sqrt(jnp.sum(delta**2, -1) + 1e-12)),
        mean(jnp.degrees(jnp.arccos(cos))),
    )


def loss_fn(outputs, batch, occlusion_limit, config):
    """outputs: model.Outputs; batch: data.Batch; occlusion_limit: scalar (may be traced)
    -> (loss scalar, metrics dict of scalars). Weights and options under config.loss."""
    lc = config.loss
    gt_valid = batch.gt_valid.astype(bool)
    include = gt_valid & (batch.gt_occlusion <= occlusion_limit)
    loc_valid = outputs.location_valid.astype(bool)
    assign_mask = gt_valid if lc.ignore_excluded else include
    locations = jax.lax.stop_gradient(outputs.locations)
    inside = None
    if lc.assign_inside_box:
        inside = jax.vmap(inside_boxes, (0, 0, 0, 0, None))(
            locations, batch.gt_center, batch.gt_rotation, batch.gt_size, lc.assign_box_margin_m
        )
    target, assigned = jax.vmap(assign, (0, 0, 0, 0, None, None, 0))(
        locations, loc_valid, batch.gt_center, assign_mask, lc.assign_k, lc.assign_radius_m, inside
    )
    positive = assigned & _take(include, target)
    ignored = assigned & ~positive
    num_pos = jnp.sum(positive)
    norm = jnp.maximum(num_pos, 1).astype(jnp.float32)

    focal = sigmoid_focal_loss(
        outputs.objectness, positive.astype(jnp.float32), lc.focal_alpha, lc.focal_gamma
    )
    obj_loss = jnp.sum(jnp.where(loc_valid & ~ignored, focal, 0.0)) / norm

    gt = [_take(x, target) for x in (batch.gt_center, batch.gt_rotation, batch.gt_size,
                                     batch.gt_axis)]  # fmt: skip
    box_loss, ax_loss, center_error, angle = _box_terms(
        outputs.locations + outputs.center_offset, outputs.log_size, outputs.axis, gt,
        positive, lc.axis_loss,
    )  # fmt: skip
    loss = lc.objectness_weight * obj_loss + lc.box_weight * box_loss + lc.axis_weight * ax_loss
    metrics = {
        "loss": loss,
        "loss/objectness": obj_loss,
        "loss/box": box_loss,
        "loss/axis": ax_loss,
        "num_positive": num_pos.astype(jnp.float32) / outputs.locations.shape[0],
        "axis_error_deg": angle,
        "center_error_m": center_error,
    }
    if outputs.refined is not None:  # the refined boxes against the first R labels
        r = outputs.refined
        n = min(config.model.refine.max_proposals, batch.gt_center.shape[1])  # then candidates
        gt = [x[:, :n] for x in (batch.gt_center, batch.gt_rotation, batch.gt_size, batch.gt_axis)]
        r_box, r_axis, r_center, r_angle = _box_terms(
            r.centers[:, :n], r.log_size[:, :n], r.axis[:, :n], gt, include[:, :n], lc.axis_loss
        )
        target, mask = quality_targets(r, batch, include)
        bce = optax.sigmoid_binary_cross_entropy(r.quality, target)
        r_quality = jnp.sum(jnp.where(mask, bce, 0.0)) / jnp.maximum(jnp.sum(mask), 1)
        loss = loss + lc.refine_box_weight * r_box + lc.refine_axis_weight * r_axis
        loss = loss + lc.refine_quality_weight * r_quality
        metrics.update({
            "loss": loss, "loss/refine_box": r_box, "loss/refine_axis": r_axis,
            "loss/refine_quality": r_quality, "refine_center_error_m": r_center,
            "refine_axis_error_deg": r_angle,
        })  # fmt: skip
        if r.calyx is not None:
            r_calyx, r_visible, r_calyx_error = calyx_terms(r, batch, include, n, config)
            loss = loss + lc.refine_calyx_weight * (r_calyx + r_visible)
            metrics.update({
                "loss": loss, "loss/refine_calyx": r_calyx, "loss/refine_calyx_visible": r_visible,
                "refine_calyx_error_m": r_calyx_error,
            })  # fmt: skip
    return loss, metrics


def calyx_terms(refined, batch, include, n: int, config):
    """(calyx loss, visibility loss, calyx error m) of the refiner's calyx points at its first n
    proposals (those drawn from the first n labels) against the labels' calyces: the L1
    distance in units of the prior radius (model.size_prior_m / 2) over the included labels
    whose calyx shows, and binary cross-entropy of the visibility logit over all included."""
    shows = include[:, :n] & batch.gt_calyx_visible[:, :n].astype(bool)
    delta = refined.calyx[:, :n] - batch.gt_calyx[:, :n]
    l1 = jnp.sum(jnp.abs(delta), -1) / (0.5 * config.model.size_prior_m)
    norm = jnp.maximum(jnp.sum(shows), 1).astype(jnp.float32)
    calyx = jnp.sum(jnp.where(shows, l1, 0.0)) / norm
    error = jnp.sum(jnp.where(shows, jnp.sqrt(jnp.sum(delta**2, -1) + 1e-12), 0.0)) / norm
    bce = optax.sigmoid_binary_cross_entropy(
        refined.calyx_visible[:, :n], shows.astype(jnp.float32)
    )
    count = jnp.maximum(jnp.sum(include[:, :n]), 1).astype(jnp.float32)
    visible = jnp.sum(jnp.where(include[:, :n], bce, 0.0)) / count
    return calyx, visible, error
