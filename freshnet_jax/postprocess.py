"""FreshNet decoding: per-location predictions -> oriented boxes, jit-able 3D NMS.

Static shapes throughout: the pre_nms_topk highest-scoring valid locations are kept
(`candidates`; the refiner may replace their boxes and rescore them, `with_refined`), greedy
NMS runs over them with `lax.fori_loop` using the exact oriented 3D IoU
(`freshnet_jax.geometry.iou_3d`), and the max_detections best survivors are returned with a
validity mask (`suppress`). With post.flip_test the predictions of a batch and of its mirror
image are averaged before decoding (`mean_outputs_with_mirrored`, `mean_refined_with_mirrored`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from freshnet_jax import geometry
from freshnet_jax.data import MIRROR


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Detections:
    """D detections per sample. centers: [B, D, 3]; sizes: [B, D, 3]; rotations: [B, D, 3, 3]
    (first column = predicted axis); axes: [B, D, 3]; scores: [B, D]; valid: [B, D] bool."""

    centers: jax.Array
    sizes: jax.Array
    rotations: jax.Array
    axes: jax.Array
    scores: jax.Array
    valid: jax.Array


def greedy_nms(centers, sizes, rotations, valid, iou_threshold: float, iou_fn=None):
    """Greedy NMS over K candidates already sorted by descending score.

    centers, sizes: [..., K, 3]; rotations: [..., K, 3, 3]; valid: [..., K] bool -> keep
    [..., K] bool: candidate i is kept when valid and its IoU with every kept candidate j < i is
    <= iou_threshold. iou_fn: (centers_a, sizes_a, rotations_a, centers_b, sizes_b,
    rotations_b) -> [..., K, K]; default geometry.iou_3d, called once on the whole batch (its
    sparse path is much slower under vmap).
    """
    iou_fn = geometry.iou_3d if iou_fn is None else iou_fn
    iou = iou_fn(centers, sizes, rotations, centers, sizes, rotations)
    flat_iou = iou.reshape((-1,) + iou.shape[-2:])
    keep = jax.vmap(lambda m, v: _greedy(m, v, iou_threshold))(
        flat_iou, valid.reshape(flat_iou.shape[:2])
    )
    return keep.reshape(valid.shape)


def _greedy(iou, valid, iou_threshold: float):
    """iou: [K, K]; valid: [K] -> keep [K] (see `greedy_nms`)."""
    k = valid.shape[0]
    earlier = jnp.arange(k)

    def body(i, keep):
        suppressed = jnp.any(keep & (earlier < i) & (iou[i] > iou_threshold))
        return keep.at[i].set(valid[i] & ~suppressed)

    return jax.lax.fori_loop(0, k, body, jnp.zeros((k,), bool))


def boxes_from_outputs(outputs):
    """model.Outputs -> (centers [B, Q, 3], sizes [B, Q, 3], rotations [B, Q, 3, 3], axes)."""
    centers = outputs.locations + outputs.center_offset
    sizes = jnp.exp(outputs.log_size)
    rotations = geometry.rotation_from_axis(outputs.axis, xnp=jnp)
    return centers, sizes, rotations, rotations[..., :, 0]


def candidates(outputs, config) -> Detections:
    """model.Outputs -> the K = min(post.pre_nms_topk, Q) highest-scoring locations as
    Detections [B, K] (sorted by score; valid: score >= post.score_threshold at a valid
    location that is the best of its post.candidate_cell_m cell). Scores are
    sigmoid(objectness)."""
    pc = config.post
    centers, sizes, rotations, axes = boxes_from_outputs(outputs)
    scores = jax.nn.sigmoid(outputs.objectness)
    valid = outputs.location_valid.astype(bool) & (scores >= pc.score_threshold)
    valid = voxel_peaks(centers, scores, valid, pc.candidate_cell_m)
    k = min(pc.pre_nms_topk, scores.shape[-1])
    top, idx = jax.lax.top_k(jnp.where(valid, scores, -1.0), k)  # [B, K]
    c, s, r, a, v = [_take(x, idx) for x in (centers, sizes, rotations, axes, valid)]
    return Detections(centers=c, sizes=s, rotations=r, axes=a, scores=top, valid=v)


def voxel_peaks(centers, scores, valid, cell_m: float):
    """centers: [B, Q, 3] predicted box centres; scores: [B, Q]; valid: [B, Q] bool -> [B, Q]
    bool: in each sample, the valid location of highest score (the first on ties) in each cube
    of side cell_m (a grid from the origin) that holds predicted centres; every valid one when
    cell_m <= 0. Many locations on one fruit predict nearly one centre: this keeps one or a
    few of them, so that a top-k leaves room for fruits with few locations."""
    if cell_m <= 0:
        return valid
    return jax.vmap(lambda c, s, v: _voxel_peaks(c, s, v, cell_m))(centers, scores, valid)


def _voxel_peaks(centers, scores, valid, cell_m: float):
    """One sample of `voxel_peaks`: [Q, 3], [Q], [Q] -> [Q]."""
    q = scores.shape[0]
    ijk = jnp.floor(centers / cell_m).astype(jnp.int32)
    rank = jnp.where(valid, -scores, jnp.inf)
    order = jnp.lexsort((jnp.arange(q), rank, ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    s = ijk[order]
    first = jnp.concatenate([jnp.ones((1,), bool), jnp.any(s[1:] != s[:-1], axis=-1)])
    return valid & jnp.zeros((q,), bool).at[order].set(first)


def with_refined(cand: Detections, refined, score_weight: float) -> Detections:
    """Candidates [B, K] whose boxes are replaced by the refiner's at their centres
    (model.Refined [B, K]) and whose scores become score^(1 - w) * sigmoid(quality)^w with
    w = score_weight, re-sorted by score (validity is kept; invalid ones stay last)."""
    rotations = geometry.rotation_from_axis(refined.axis, xnp=jnp)
    q = jax.nn.sigmoid(refined.quality)
    scores = jnp.where(
        cand.valid, jnp.maximum(cand.scores, 0.0) ** (1.0 - score_weight) * q**score_weight, -1.0
    )
    out = dataclasses.replace(
        cand, centers=refined.centers, sizes=jnp.exp(refined.log_size),
        rotations=rotations, axes=rotations[..., :, 0], scores=scores,
    )  # fmt: skip
    _, order = jax.lax.top_k(scores, scores.shape[-1])
    return jax.tree.map(lambda x: _take(x, order), out)


def _mean(x, y, vector: bool = False):
    """(x + y) / 2 with y mirrored back first when it is a camera-frame vector [..., 3]."""
    return (x + (y * MIRROR if vector else y)) / 2


def _mean_axis(x, y, symmetric: bool = False):
    """The unit mean direction of x and y [..., 3], y mirrored back first. symmetric: the axes'
    signs carry nothing (loss.axis_loss 'abs_cos'), so y is turned to x's side before the sum;
    otherwise two opposite guesses would sum to a direction far from both."""
    y = y * MIRROR
    if symmetric:
        y = jnp.where(jnp.sum(x * y, -1, keepdims=True) < 0, -y, y)
    return geometry.unit(x + y)


def mean_outputs_with_mirrored(a, b, symmetric: bool = False):
    """The flip test's first stage: `a` the model.Outputs of a batch, `b` those of its mirror
    image (`data.mirror_batch`; location q of one is the mirror image of location q of the
    other), mirrored back and averaged: objectness logits, centre offsets and log sizes by
    their mean, axes by their normalised sum (`_mean_axis`; symmetric for 'abs_cos'); a's
    locations and validity. Exactly mirror-equivariant: swapping the two inputs gives the
    mirror image (up to the axes' signs when symmetric)."""
    return dataclasses.replace(
        a,
        objectness=_mean(a.objectness, b.objectness),
        center_offset=_mean(a.center_offset, b.center_offset, True),
        log_size=_mean(a.log_size, b.log_size),
        axis=_mean_axis(a.axis, b.axis, symmetric),
    )


def mean_refined_with_mirrored(a, b, symmetric: bool = False):
    """The flip test's refiner: `a` the model.Refined at proposals of a batch, `b` the refiner's
    at the mirrored proposals of its mirror image, mirrored back and averaged as
    `mean_outputs_with_mirrored` (centres, calyces, log sizes, quality and visibility logits by
    their mean, axes by their normalised sum)."""
    out = dataclasses.replace(
        a,
        centers=_mean(a.centers, b.centers, True),
        log_size=_mean(a.log_size, b.log_size),
        axis=_mean_axis(a.axis, b.axis, symmetric),
        quality=_mean(a.quality, b.quality),
    )
    if a.calyx is None:
        return out
    return dataclasses.replace(
        out, calyx=_mean(a.calyx, b.calyx, True),
        calyx_visible=_mean(a.calyx_visible, b.calyx_visible),
    )  # fmt: skip


def suppress(cand: Detections, config, iou_fn=None) -> Detections:
    """Greedy NMS over score-sorted candidates [B, K] -> the config.post.max_detections best
    survivors as Detections [B, D] (zero-padded, valid False, when D > K)."""
    pc = config.post
    keep = greedy_nms(cand.centers, cand.sizes, cand.rotations, cand.valid, pc.nms_iou, iou_fn)
    d = min(pc.max_detections, keep.shape[-1])
    _, sel = jax.lax.top_k(jnp.where(keep, cand.scores, -1.0), d)  # [B, D]
    out = [_take(x, sel) for x in (cand.centers, cand.sizes, cand.rotations, cand.axes)]
    out += [_take(cand.scores, sel), _take(keep, sel)]
    pad = pc.max_detections - d
    if pad:
        out = [jnp.pad(o, [(0, 0), (0, pad)] + [(0, 0)] * (o.ndim - 2)) for o in out]
    c, s, r, a, sc, v = out
    return Detections(
        centers=c, sizes=s, rotations=r, axes=a, scores=jnp.where(v, sc, 0.0), valid=v
    )


def decode(outputs, config, iou_fn=None) -> Detections:
    """model.Outputs -> Detections with D = config.post.max_detections (jit-able; config is
    static): `candidates`, then `suppress`."""
    return suppress(candidates(outputs, config), config, iou_fn)


def _take(x, idx):
    """x: [B, Q, ...], idx: [B, K] -> [B, K, ...]."""
    return jax.vmap(lambda a, i: a[i])(x, idx)
