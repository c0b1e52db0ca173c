"""Tests of freshnet_jax.losses: focal, DIoU, axis losses, assignment and the masked loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from freshnet_jax import losses
from freshnet_jax.data import Batch
from freshnet_jax.geometry import rotation_from_axis
from freshnet_jax.model import Outputs, Refined, default_model_config


def test_focal_loss_hand_values():
    got = losses.sigmoid_focal_loss(jnp.array([0.0, 2.0]), jnp.array([1.0, 0.0]), 0.25, 2.0)
    p = 1.0 / (1.0 + np.exp(-2.0))
    want = [0.25 * 0.5**2 * np.log(2.0), 0.75 * p**2 * np.log1p(np.exp(2.0))]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # gamma = 0, alpha = 0.5 is half the binary cross-entropy, also for large logits.
    got = losses.sigmoid_focal_loss(jnp.array([-30.0, 30.0]), jnp.array([1.0, 1.0]), 0.5, 0.0)
    np.testing.assert_allclose(got, [15.0, 0.5 * np.log1p(np.exp(-30.0))], rtol=1e-6)


def test_diou_hand_values():
    one = jnp.ones(3)
    offsets = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [2.0, 0.0, 0.0]])
    got = losses.aligned_diou_loss(offsets, jnp.tile(one, (3, 1)), jnp.tile(one, (3, 1)))
    want = [0.0, 1.0 - 1.0 / 3.0 + 0.25 / 4.25, 1.0 + 4.0 / 11.0]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    # A box inside another: IoU = volume ratio, enclosing box = the larger one.
    got = losses.aligned_diou_loss(jnp.array([0.1, 0.0, 0.0]), jnp.full(3, 0.5), jnp.full(3, 2.0))
    np.testing.assert_allclose(got, 1.0 - 0.125 / 8.0 + 0.01 / 12.0, rtol=1e-6)


def test_axis_loss_variants():
    a = jnp.array([[1.0, 0.0, 0.0]] * 3)
    b = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(losses.axis_loss(a, b, "cos"), [0.0, 2.0, 1.0])
    np.testing.assert_allclose(losses.axis_loss(a, b, "abs_cos"), [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="axis_loss"):
        losses.axis_loss(a, b, "sin")


def assign_reference(locations, loc_valid, centers, mask, k, radius, inside=None):
    q = len(locations)
    best = np.full(q, np.inf)
    target = np.zeros(q, int)
    for m in np.flatnonzero(mask):
        d = np.linalg.norm(locations - centers[m], axis=1)
        d[~loc_valid] = np.inf
        pick = d.copy()
        if inside is not None and np.any(inside[m] & loc_valid):
            pick[~inside[m]] = np.inf
        for i in np.argsort(pick, kind="stable")[:k]:
            if not np.isfinite(pick[i]):
                continue
            if d[i] <= radius and d[i] < best[i]:
                best[i], target[i] = d[i], m
    return target, np.isfinite(best)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_assign_picks_k_nearest_locations(seed):
    rng = np.random.default_rng(seed)
    locations = rng.uniform(0, 1, (60, 3))
    loc_valid = rng.uniform(size=60) < 0.9
    centers = rng.uniform(0, 1, (7, 3))
    mask = np.array([True, True, False, True, True, True, False])
    target, positive = losses.assign(
        jnp.asarray(locations), loc_valid, jnp.asarray(centers), mask, 4, 0.35
    )
    want_target, want_positive = assign_reference(locations, loc_valid, centers, mask, 4, 0.35)
    np.testing.assert_array_equal(positive, want_positive)
    np.testing.assert_array_equal(np.asarray(target)[want_positive], want_target[want_positive])
    assert positive.sum() > 10 and not positive[~loc_valid].any()


def test_assign_inside_boxes_against_a_loop():
    """Boxes of random orientation and sizes: a fruit takes its nearest locations inside its box
    (fewer than k if fewer are), the k nearest of all when none is inside."""
    held = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        locations = rng.uniform(0, 1, (300, 3))
        loc_valid = rng.uniform(size=300) < 0.9
        centers = rng.uniform(0, 1, (6, 3))
        sizes = rng.uniform(0.1, 0.3, (6, 3))
        rotations = rotation_from_axis(rng.normal(size=(6, 3)))
        sizes[5] = 0.001  # holds no location
        mask = np.array([True, True, True, False, True, True])
        inside = np.zeros((6, 300), bool)
        for m in range(6):
            local = (locations - centers[m]) @ rotations[m]
            inside[m] = np.all(np.abs(local) <= sizes[m] / 2 + 0.01, axis=1)
        got = losses.inside_boxes(jnp.asarray(locations), jnp.asarray(centers),
                                  jnp.asarray(rotations), jnp.asarray(sizes), 0.01)  # fmt: skip
        np.testing.assert_array_equal(got, inside)
        target, positive = losses.assign(
            jnp.asarray(locations), loc_valid, jnp.asarray(centers), mask, 4, 0.5, jnp.asarray(got)
        )
        want_target, want_positive = assign_reference(
            locations, loc_valid, centers, mask, 4, 0.5, inside
        )
        np.testing.assert_array_equal(positive, want_positive)
        np.testing.assert_array_equal(np.asarray(target)[want_positive], want_target[want_positive])
        near5 = np.argsort(np.where(loc_valid, np.linalg.norm(locations - centers[5], axis=1), 9))
        assert positive[near5[:4]].all()  # no location inside: the 4 nearest
        held += list((inside & loc_valid).sum(axis=1)[mask][:-1])
    held = np.asarray(held)
    assert (held == 0).any() and ((held >= 1) & (held < 4)).any() and (held >= 4).any()


def make_problem(axis_sign=1.0):
    """Two samples, Q = 5 locations, M = 2 fruits (the second 60 % occluded); location 0 is at
    fruit 0, location 1 at fruit 1, the rest far away."""
    axes = np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]])
    centers = np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0]])
    locations = np.array([[0.01, 0.0, 2.0], [0.5, 0.01, 2.0], [3, 3, 3], [4, 4, 4], [5, 5, 5]])
    b = 2
    batch = Batch(
        points=np.zeros((b, 4, 6)),
        point_valid=np.ones((b, 4), bool),
        image=np.zeros((b, 4, 4, 3)),
        K_image=np.tile(np.eye(3), (b, 1, 1)),
        gt_center=np.tile(centers, (b, 1, 1)),
        gt_size=np.full((b, 2, 3), 0.08),
        gt_rotation=np.tile(rotation_from_axis(axes), (b, 1, 1, 1)),
        gt_axis=np.tile(axes, (b, 1, 1)),
        gt_occlusion=np.tile([0.1, 0.6], (b, 1)),
        gt_valid=np.ones((b, 2), bool),
        gt_calyx_visible=np.ones((b, 2), bool),
        gt_calyx=np.tile(centers + 0.04 * axes, (b, 1, 1)),
        neighbors=(),
        interp=(),
    )
    pred_axis = np.zeros((b, 5, 3))
    pred_axis[:, :2] = axis_sign * axes
    pred_axis[:, 2:] = [0, 0, 1]
    outputs = Outputs(
        locations=jnp.tile(jnp.asarray(locations), (b, 1, 1)),
        location_valid=jnp.ones((b, 5), bool),
        objectness=jnp.zeros((b, 5)),
        center_offset=jnp.tile(jnp.asarray(centers[[0, 1, 0, 0, 0]] - locations), (b, 1, 1)),
        log_size=jnp.full((b, 5, 3), np.log(0.08)),
        axis=jnp.asarray(pred_axis),
    )
    return outputs, batch


def loss_config(axis_loss="cos"):
    c = default_model_config()
    c.loss.update(assign_k=1, assign_radius_m=0.1, axis_loss=axis_loss)
    return c


def test_loss_fn_masks_fruits_over_the_occlusion_limit():
    outputs, batch = make_problem()
    c = loss_config()
    loss, m = jax.jit(lambda o, b, limit: losses.loss_fn(o, b, limit, c))(outputs, batch, 0.5)
    assert float(m["num_positive"]) == 1.0  # one fruit per sample is within the limit.
    # Objectness logits 0 (p = 1/2), alpha 0.25, gamma 2: a positive costs 0.25 (1/2)^2 ln 2, a
    # background location 0.75 (1/2)^2 ln 2; 2 positives, 6 background, 2 ignored, over 2.
    focal = (2 * 0.25 + 6 * 0.75) * 0.25 * np.log(2.0) / 2
    assert float(m["loss/objectness"]) == pytest.approx(focal, rel=1e-6)
    assert float(loss) == pytest.approx(focal, rel=1e-6)
    assert float(m["loss/box"]) == pytest.approx(0.0, abs=1e-5)
    assert float(m["loss/axis"]) == pytest.approx(0.0, abs=1e-6)
    # Objectness at the excluded fruit's location is ignored; at background it counts.
    bump = outputs.objectness.at[:, 1].set(5.0)
    loss_ignored, _ = losses.loss_fn(dataclass_replace(outputs, objectness=bump), batch, 0.5, c)
    assert float(loss_ignored) == pytest.approx(float(loss), rel=1e-6)
    bump = outputs.objectness.at[:, 3].set(5.0)
    loss_bg, _ = losses.loss_fn(dataclass_replace(outputs, objectness=bump), batch, 0.5, c)
    assert float(loss_bg) > float(loss) + 0.1
    _, m_all = losses.loss_fn(outputs, batch, 1.0, c)
    assert float(m_all["num_positive"]) == 2.0
    # The fruits' locations lie inside their boxes: inside-box assignment changes nothing here.
    c.loss.assign_inside_box = True
    loss_in, m_in = jax.jit(lambda o, b, limit: losses.loss_fn(o, b, limit, c))(outputs, batch, 0.5)
    assert float(m_in["num_positive"]) == 1.0
    assert float(loss_in) == pytest.approx(float(loss), rel=1e-6)


def test_refine_losses_vanish_at_the_truth_and_respect_the_limit():
    outputs, batch = make_problem()
    c = loss_config()
    c.model.refine.update(enabled=True, max_proposals=2)
    c.loss.refine_quality_weight = 0.0  # test_quality_targets_and_loss checks it
    exact = Refined(
        centers=jnp.asarray(batch.gt_center),
        log_size=jnp.log(jnp.asarray(batch.gt_size)),
        axis=jnp.asarray(batch.gt_axis),
        quality=jnp.zeros((2, 2)),
    )
    base, m0 = losses.loss_fn(outputs, batch, 0.5, c)
    loss, m = losses.loss_fn(dataclass_replace(outputs, refined=exact), batch, 0.5, c)
    assert float(m["loss/refine_box"]) == pytest.approx(0.0, abs=1e-6)
    assert float(m["loss/refine_axis"]) == pytest.approx(0.0, abs=1e-6)
    assert float(loss) == pytest.approx(float(base), rel=1e-6)
    # Fruit 1 (60% occluded) is over the 0.5 limit: a wrong box there costs nothing...
    wrong = np.asarray(exact.centers).copy()
    wrong[:, 1] += [0.02, 0.0, 0.0]
    axis = np.asarray(exact.axis).copy()
    axis[:, 1] = -axis[:, 1]
    off = dataclass_replace(exact, centers=jnp.asarray(wrong), axis=jnp.asarray(axis))
    _, m = losses.loss_fn(dataclass_replace(outputs, refined=off), batch, 0.5, c)
    assert float(m["loss/refine_box"]) == pytest.approx(0.0, abs=1e-6)
    # ... and within the limit it is counted, the reversed axis as 1 - cos = 2 (averaged).
    _, m = losses.loss_fn(dataclass_replace(outputs, refined=off), batch, 1.0, c)
    assert float(m["refine_center_error_m"]) == pytest.approx(0.01, rel=1e-4)  # (0 + 0.02) / 2
    assert float(m["loss/refine_axis"]) == pytest.approx(1.0, rel=1e-5)
    assert float(m["refine_axis_error_deg"]) == pytest.approx(90.0, rel=1e-4)
    assert float(m["loss/refine_box"]) > 0.1


def test_calyx_terms_hand_values_and_masks():
    """The calyx loss is the L1 distance in prior radii over included labels whose calyx shows;
    the visibility cross-entropy covers every included label."""
    outputs, batch = make_problem()  # fruit 0 at 10%, fruit 1 at 60% occlusion
    c = loss_config()
    c.model.refine.update(enabled=True, max_proposals=2, calyx_keypoint=True)
    c.loss.refine_quality_weight = 0.0
    shown = np.array([[True, True], [False, True]])
    batch = dataclass_replace(batch, gt_calyx_visible=shown)
    calyx = np.asarray(batch.gt_calyx).copy()
    calyx[0, 0] += [0.003, -0.004, 0.0]  # 5 mm off, L1 7 mm
    calyx[1, 0] += [0.05, 0.0, 0.0]  # its calyx does not show: not counted
    calyx[:, 1] += [0.0, 0.0, 0.1]  # fruit 1 is over the 0.5 limit
    exact = Refined(
        centers=jnp.asarray(batch.gt_center),
        log_size=jnp.log(jnp.asarray(batch.gt_size)),
        axis=jnp.asarray(batch.gt_axis),
        quality=jnp.zeros((2, 2)),
        calyx=jnp.asarray(calyx),
        calyx_visible=jnp.asarray([[20.0, 0.0], [0.0, 0.0]]),
    )
    base, _ = losses.loss_fn(outputs, batch, 0.5, c)
    loss, m = losses.loss_fn(dataclass_replace(outputs, refined=exact), batch, 0.5, c)
    assert float(m["loss/refine_calyx"]) == pytest.approx(0.007 / 0.0375, rel=1e-4)
    assert float(m["refine_calyx_error_m"]) == pytest.approx(0.005, rel=1e-4)
    # Visibility: logit 20 for a shown calyx (~0) and 0 for a hidden one (log 2), over 2 labels.
    assert float(m["loss/refine_calyx_visible"]) == pytest.approx(np.log(2.0) / 2, rel=1e-4)
    want = float(base) + c.loss.refine_calyx_weight * (0.007 / 0.0375 + np.log(2.0) / 2)
    assert float(loss) == pytest.approx(want, rel=1e-5)
    # Within the limit fruit 1's 10 cm counts too (L1 0.1 m, over 3 shown calyces).
    _, m = losses.loss_fn(dataclass_replace(outputs, refined=exact), batch, 1.0, c)
    assert float(m["loss/refine_calyx"]) == pytest.approx((0.007 + 0.2) / 3 / 0.0375, rel=1e-4)


def test_quality_targets_and_loss():
    outputs, batch = make_problem()  # fruit 0 at 10%, fruit 1 at 60% occlusion; 8 cm cubes
    c = loss_config()
    c.model.refine.update(enabled=True, max_proposals=2)
    # Proposals: the two labels, then candidates: fruit 0 shifted 2 cm along x (IoU 6 / 10),
    # the occluded fruit 1 shifted 2 cm, a box 1 m from every fruit.
    centers = np.concatenate([batch.gt_center, batch.gt_center + [0.02, 0, 0]], axis=1)
    centers = np.concatenate([centers, [[[1.0, 1.0, 2.0]]] * 2], axis=1)  # [2, 5, 3]
    refined = Refined(
        centers=jnp.asarray(centers),
        log_size=jnp.full((2, 5, 3), np.log(0.08)),
        axis=jnp.zeros((2, 5, 3)),
        quality=jnp.zeros((2, 5)),
    )
    include = jnp.asarray(batch.gt_occlusion <= 0.5)
    target, mask = losses.quality_targets(refined, batch, include)
    np.testing.assert_allclose(target[0], [1.0, 1.0, 0.6, 0.6, 0.0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(mask[0], [True, False, True, False, True])
    _, m = losses.loss_fn(dataclass_replace(outputs, refined=refined), batch, 0.5, c)
    p = 0.5  # sigmoid(0): the cross-entropy of each kept slot against its target
    want = np.mean([-(t * np.log(p) + (1 - t) * np.log(1 - p)) for t in (1.0, 0.6, 0.0)])
    assert float(m["loss/refine_quality"]) == pytest.approx(want, rel=1e-5)
    good = dataclass_replace(refined, quality=jnp.asarray([[9.0, 0.0, 0.4, 0.0, -9.0]] * 2))
    _, m_good = losses.loss_fn(dataclass_replace(outputs, refined=good), batch, 0.5, c)
    assert float(m_good["loss/refine_quality"]) < float(m["loss/refine_quality"]) - 0.2
    # Over the limit fruit 1 counts too (its own box: target 1).
    _, mask = losses.quality_targets(refined, batch, jnp.ones((2, 2), bool))
    assert bool(mask.all())


def test_refine_proposals_are_noisy_label_centres():
    _, batch = make_problem()
    c = loss_config()
    c.model.refine.update(enabled=True, max_proposals=1, proposal_noise_m=0.01)
    p = losses.refine_proposals(batch, jax.random.key(0), c)
    assert p.shape == (2, 1, 3)
    # The noise is N(0, proposal_noise_m) per coordinate: over 4,096 draws its std is 0.01.
    keys = jax.random.split(jax.random.key(1), 4096)
    draws = jax.vmap(lambda k: losses.refine_proposals(batch, k, c))(keys)
    d = np.asarray(draws) - batch.gt_center[None, :, :1]
    assert np.std(d) == pytest.approx(0.01, rel=0.03) and abs(np.mean(d)) < 5e-4


def test_loss_fn_axis_variants():
    outputs, batch = make_problem(axis_sign=-1.0)
    _, m = losses.loss_fn(outputs, batch, 1.0, loss_config("cos"))
    assert float(m["loss/axis"]) == pytest.approx(2.0, rel=1e-5)
    assert float(m["axis_error_deg"]) == pytest.approx(180.0, abs=0.1)
    _, m = losses.loss_fn(outputs, batch, 1.0, loss_config("abs_cos"))
    assert float(m["loss/axis"]) == pytest.approx(0.0, abs=1e-5)


def dataclass_replace(outputs, **kw):
    import dataclasses

    return dataclasses.replace(outputs, **kw)
