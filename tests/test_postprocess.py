"""Tests of freshnet_jax.postprocess: greedy 3D NMS against a slow numpy reference, decoding."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from freshnet_jax import geometry, postprocess
from freshnet_jax.data import MIRROR
from freshnet_jax.model import Outputs, Refined, default_model_config


def aligned_iou_numpy(ca, sa, cb, sb):
    """IoU of axis-aligned boxes (all pairs), written out in numpy."""
    lo = np.maximum(ca[:, None] - sa[:, None] / 2, cb[None] - sb[None] / 2)
    hi = np.minimum(ca[:, None] + sa[:, None] / 2, cb[None] + sb[None] / 2)
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    return inter / (np.prod(sa, -1)[:, None] + np.prod(sb, -1)[None] - inter)


def greedy_reference(iou, valid, threshold):
    kept = []
    for i in range(len(valid)):
        if valid[i] and all(iou[i, j] <= threshold for j in kept):
            kept.append(i)
    keep = np.zeros(len(valid), bool)
    keep[kept] = True
    return keep


def random_boxes(rng, n, spread=0.2):
    centers = rng.uniform(0, spread, (n, 3))
    sizes = rng.uniform(0.05, 0.1, (n, 3))
    axes = rng.normal(size=(n, 3))
    return centers, sizes, geometry.rotation_from_axis(axes)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_greedy_nms_matches_reference_axis_aligned(seed):
    rng = np.random.default_rng(seed)
    centers, sizes, _ = random_boxes(rng, 40)
    rotations = np.tile(np.eye(3), (40, 1, 1))
    valid = rng.uniform(size=40) < 0.85

    def aligned_iou(ca, sa, ra, cb, sb, rb):
        lo = jnp.maximum(ca[:, None] - sa[:, None] / 2, cb[None] - sb[None] / 2)
        hi = jnp.minimum(ca[:, None] + sa[:, None] / 2, cb[None] + sb[None] / 2)
        inter = jnp.prod(jnp.clip(hi - lo, 0, None), axis=-1)
        return inter / (jnp.prod(sa, -1)[:, None] + jnp.prod(sb, -1)[None] - inter)

    nms = jax.jit(postprocess.greedy_nms, static_argnums=(4, 5))
    keep = nms(centers, sizes, rotations, valid, 0.2, aligned_iou)
    want = greedy_reference(aligned_iou_numpy(centers, sizes, centers, sizes), valid, 0.2)
    np.testing.assert_array_equal(keep, want)
    assert 3 < want.sum() < valid.sum()


@pytest.mark.parametrize("seed", [0, 1])
def test_greedy_nms_oriented_matches_reference(seed):
    rng = np.random.default_rng(seed)
    centers, sizes, rotations = random_boxes(rng, 24)
    valid = np.ones(24, bool)
    keep = jax.jit(postprocess.greedy_nms, static_argnums=4)(centers, sizes, rotations, valid, 0.1)
    iou = np.asarray(geometry.iou_3d(centers, sizes, rotations, centers, sizes, rotations))
    np.testing.assert_array_equal(keep, greedy_reference(iou, valid, 0.1))
    assert 1 < keep.sum() < 24


def test_decode_keeps_best_of_duplicates_and_pads():
    c = default_model_config()
    c.post.update(score_threshold=0.3, nms_iou=0.2, pre_nms_topk=6, max_detections=4)
    # Q = 8 locations: two fruits, each predicted by several locations, plus low scores.
    loc = np.array(
        [[0, 0, 2], [0.01, 0, 2], [0, 0.01, 2], [0.5, 0, 2], [0.51, 0, 2]] + [[1, 1, 3]] * 3
    )
    logits = np.array([2.0, 1.0, 3.0, 0.5, 1.5, -3.0, -3.0, -3.0])
    axis = np.tile([0.0, 0.0, -2.0], (8, 1))
    outputs = Outputs(
        locations=jnp.asarray(loc[None], jnp.float32),
        location_valid=jnp.ones((1, 8), bool),
        objectness=jnp.asarray(logits[None], jnp.float32),
        center_offset=jnp.zeros((1, 8, 3)),
        log_size=jnp.full((1, 8, 3), np.log(0.08)),
        axis=jnp.asarray(axis[None] / 2.0, jnp.float32),
    )
    det = jax.jit(lambda o: postprocess.decode(o, c))(outputs)
    assert det.centers.shape == (1, 4, 3) and det.rotations.shape == (1, 4, 3, 3)
    np.testing.assert_array_equal(det.valid[0], [True, True, False, False])
    np.testing.assert_allclose(det.centers[0, :2], loc[[2, 4]], atol=1e-6)
    np.testing.assert_allclose(det.scores[0, :2], 1 / (1 + np.exp(-logits[[2, 4]])), rtol=1e-6)
    np.testing.assert_allclose(det.rotations[0, :, :, 0], det.axes[0], atol=1e-6)
    np.testing.assert_allclose(det.axes[0, 0], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(det.sizes[0, 0], 0.08, rtol=1e-5)
    assert np.all(np.asarray(det.scores[0, 2:]) == 0)


def test_voxel_peaks_matches_reference():
    """The best valid location of each cell of the predicted centres, against a dict loop;
    cell 0 keeps every valid one."""
    rng = np.random.default_rng(0)
    centers = rng.uniform(-0.1, 0.1, (2, 200, 3)).astype(np.float32)
    scores = rng.uniform(size=(2, 200)).astype(np.float32)
    valid = rng.uniform(size=(2, 200)) > 0.2
    got = np.asarray(
        jax.jit(postprocess.voxel_peaks, static_argnums=3)(centers, scores, valid, 0.03)
    )
    for b in range(2):
        best = {}
        for i in np.flatnonzero(valid[b]):
            key = tuple(np.floor(centers[b, i] / np.float32(0.03)).astype(int))
            if key not in best or scores[b, i] > scores[b, best[key]]:
                best[key] = i
        np.testing.assert_array_equal(np.flatnonzero(got[b]), sorted(best.values()))
    assert 20 < got.sum() < 300
    np.testing.assert_array_equal(postprocess.voxel_peaks(centers, scores, valid, 0.0), valid)


def test_candidates_one_per_cell():
    """post.candidate_cell_m: of the first fruit's three nearby locations only the best stays a
    candidate, so the top-k (here 2) reaches the second fruit."""
    c = default_model_config()
    c.post.update(score_threshold=0.1, pre_nms_topk=2, candidate_cell_m=0.05)
    loc = np.array([[0.01, 0.01, 2.01], [0.02, 0.01, 2.01], [0.01, 0.02, 2.02], [0.51, 0, 2.01]])
    outputs = Outputs(
        locations=jnp.asarray(loc[None], jnp.float32),
        location_valid=jnp.ones((1, 4), bool),
        objectness=jnp.asarray([[2.0, 3.0, 1.0, 0.0]]),
        center_offset=jnp.zeros((1, 4, 3)),
        log_size=jnp.full((1, 4, 3), np.log(0.08)),
        axis=jnp.tile(jnp.asarray([0.0, 0.0, 1.0]), (1, 4, 1)),
    )
    cand = postprocess.candidates(outputs, c)
    np.testing.assert_allclose(cand.centers[0], loc[[1, 3]], atol=1e-6)
    np.testing.assert_array_equal(cand.valid[0], [True, True])
    c.post.candidate_cell_m = 0.0
    np.testing.assert_allclose(
        postprocess.candidates(outputs, c).centers[0], loc[[1, 0]], atol=1e-6
    )


def test_with_refined_rescores_and_resorts():
    # Three candidates sorted by first-stage score; the refiner rates the second best highest.
    cand = postprocess.Detections(
        centers=jnp.zeros((1, 3, 3)), sizes=jnp.ones((1, 3, 3)),
        rotations=jnp.tile(jnp.eye(3), (1, 3, 1, 1)), axes=jnp.zeros((1, 3, 3)),
        scores=jnp.asarray([[0.8, 0.5, -1.0]]), valid=jnp.asarray([[True, True, False]]),
    )  # fmt: skip
    axis = np.array([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    refined = Refined(
        centers=jnp.asarray([[[0.0, 0, 1], [0, 0, 2], [0, 0, 3]]]),
        log_size=jnp.log(jnp.full((1, 3, 3), 0.07)),
        axis=jnp.asarray(axis),
        quality=jnp.asarray([[-2.0, 2.0, 5.0]]),
    )
    q = 1 / (1 + np.exp(-np.array([-2.0, 2.0])))
    out = postprocess.with_refined(cand, refined, 0.5)
    np.testing.assert_allclose(out.scores[0, :2], np.sqrt([0.5 * q[1], 0.8 * q[0]]), rtol=1e-6)
    assert float(out.scores[0, 2]) == -1.0 and not bool(out.valid[0, 2])  # invalid stays last
    np.testing.assert_allclose(out.centers[0, :, 2], [2, 1, 3])
    np.testing.assert_allclose(out.axes[0], axis[0, [1, 0, 2]], atol=1e-6)
    np.testing.assert_allclose(out.sizes, 0.07, rtol=1e-6)
    # Weight 0 keeps the first stage's scores and order.
    out = postprocess.with_refined(cand, refined, 0.0)
    np.testing.assert_allclose(out.scores[0, :2], [0.8, 0.5], rtol=1e-6)
    np.testing.assert_allclose(out.centers[0, :, 2], [1, 2, 3])


def test_flip_mean_of_axes_symmetric_for_abs_cos():
    """Two opposite guesses of a fruit's axis: 'cos' averages them to the normalised sum (the
    side is uncertain), 'abs_cos' (axis signs carry nothing) to the line they share."""
    n = 4
    a_axis = np.tile([1.0, 0.0, 0.0], (1, n, 1))
    other = np.array([-0.98, 0.2, 0.0]) / np.hypot(0.98, 0.2)  # nearly the opposite of a's
    outputs = Outputs(
        locations=jnp.zeros((1, n, 3)), location_valid=jnp.ones((1, n), bool),
        objectness=jnp.zeros((1, n)), center_offset=jnp.zeros((1, n, 3)),
        log_size=jnp.zeros((1, n, 3)), axis=jnp.asarray(a_axis),
    )  # fmt: skip
    mirrored = dataclasses.replace(outputs, axis=jnp.asarray(np.tile(other * MIRROR, (1, n, 1))))
    plain = postprocess.mean_outputs_with_mirrored(outputs, mirrored)
    expected = (a_axis[0, 0] + other) / np.linalg.norm(a_axis[0, 0] + other)
    np.testing.assert_allclose(plain.axis[0], np.tile(expected, (n, 1)), atol=1e-6)
    assert geometry.angle_between(np.asarray(plain.axis[0, 0]), a_axis[0, 0]) > 80.0
    sym = postprocess.mean_outputs_with_mirrored(outputs, mirrored, symmetric=True)
    line = (a_axis[0, 0] - other) / np.linalg.norm(a_axis[0, 0] - other)
    np.testing.assert_allclose(sym.axis[0], np.tile(line, (n, 1)), atol=1e-6)
    assert geometry.angle_between(np.asarray(sym.axis[0, 0]), a_axis[0, 0]) < 6.0
    # The refiner's axes average the same way.
    refined = Refined(
        centers=jnp.zeros((1, n, 3)), log_size=jnp.zeros((1, n, 3)),
        axis=outputs.axis, quality=jnp.zeros((1, n)),
    )  # fmt: skip
    refined_m = dataclasses.replace(refined, axis=mirrored.axis)
    out = postprocess.mean_refined_with_mirrored(refined, refined_m, symmetric=True)
    np.testing.assert_allclose(out.axis, sym.axis, atol=1e-6)
