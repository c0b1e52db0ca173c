"""Tests of freshnet_jax.model: bilinear sampling, shapes, finiteness, image-branch weights, and
that the whole network (with the loss) overfits a tiny problem."""

import dataclasses
import functools

import flax.linen
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from freshnet_jax import data, losses, model
from freshnet_jax.geometry import rotation_from_axis


def tiny_config(fusion="concat"):
    c = model.default_model_config()
    c.data.update(num_points=160, image_size=(16, 24), max_labels=4)
    c.model.update(
        point_channels=8, sa_centers=(48, 16, 8), sa_neighbors=(8, 8, 4),
        sa_radius_m=(0.1, 0.3, 0.8), sa_channels=((16, 16), (16, 32), (32, 32)),
        fp_channels=(32, 16), image_channels=(8, 8), image_strides=(2, 1), image_groups=2,
        head_channels=16, fusion=fusion,
    )  # fmt: skip
    c.loss.update(assign_k=3, assign_radius_m=0.15)
    c.model.refine.enabled = False  # the first stage alone; refine_config() adds the refiner
    return c


def scene(rng, config):
    """A leaf-green background plane at z ~ 2 m with three red fruits (points on spheres of
    radius 4 cm in front of it); the image is the points' colours splatted at their pixels."""
    dc = config.data
    hi, wi = dc.image_size
    K = np.array([[20.0, 0, wi / 2], [0, 20.0, hi / 2], [0, 0, 1]])
    centers = np.stack([rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.3, 0.3, 3), np.full(3, 1.9)], 1)
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    n_fruit = 20
    d = rng.normal(size=(3, n_fruit, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    fruit = (centers[:, None] + 0.04 * d).reshape(-1, 3)
    # Colour code the calyx side (a darker cap around +axis), as a cue for the axis.
    dark = (np.einsum("mpc,mc->mp", d, axes) > 0.6).reshape(-1)
    fruit_rgb = np.where(dark[:, None], [0.3, 0.05, 0.05], [0.85, 0.1, 0.1])
    n_bg = dc.num_points - len(fruit)
    bg = np.stack([rng.uniform(-1, 1, n_bg), rng.uniform(-0.6, 0.6, n_bg), np.full(n_bg, 2.0)], 1)
    xyz = np.concatenate([fruit, bg])
    rgb = np.concatenate([fruit_rgb, np.tile([0.2, 0.5, 0.15], (n_bg, 1))])
    order = rng.permutation(len(xyz))
    xyz, rgb = xyz[order], rgb[order]
    image = np.zeros((hi, wi, 3), np.float32)
    uv = xyz @ K.T
    uv = np.clip((uv[:, :2] / uv[:, 2:]).astype(int), 0, [wi - 1, hi - 1])
    image[uv[::-1, 1], uv[::-1, 0]] = rgb[::-1]
    s = dict(
        points=np.concatenate([xyz, rgb], 1).astype(np.float32),
        point_valid=np.ones(len(xyz), bool),
        image=image,
        K_image=K.astype(np.float32),
    )
    labels = type("L", (), {})()
    labels.center, labels.size = centers, np.full((3, 3), 0.08)
    labels.rotation, labels.axis = rotation_from_axis(axes), axes
    labels.occlusion, labels.calyx_visible = np.zeros(3), np.ones(3, bool)
    calyx = (centers + 0.04 * axes) @ K.T
    labels.calyx_uv = calyx[:, :2] / calyx[:, 2:]
    s.update(data._pad_labels(labels, dc.max_labels, K))
    s.update(data.neighborhoods(xyz, s["point_valid"], config))
    if config.model.refine.enabled:  # the refiner's RGB-D: the image and a z-buffer of the points
        depth = np.full((hi, wi), np.inf, np.float32)
        np.minimum.at(depth, (uv[:, 1], uv[:, 0]), xyz[:, 2])
        s.update(source_rgb=(image * 255).astype(np.uint8), K_source=K.astype(np.float32))
        s["source_depth"] = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return s


def refine_config():
    c = tiny_config()
    c.data.source_size = c.data.image_size
    c.model.refine.update(
        enabled=True, patch_px=8, channels=(8, 8), strides=(2, 2), groups=2, hidden=16,
        max_proposals=3, train_candidates=4,
    )  # fmt: skip
    return c


def init(net, batch, seed=0):
    return jax.jit(net.init)(jax.random.PRNGKey(seed), batch)


def make_batch(config, n=2, seed=0):
    rng = np.random.default_rng(seed)
    return jax.tree.map(jnp.asarray, data.collate([scene(rng, config) for _ in range(n)]))


@functools.cache
def refiner_setup():
    """(config, batch, variables, proposals, refine) of `refine_config()` for the refiner
    tests: `refine(params, batch, proposals)` is jitted once for all of them."""
    c = refine_config()
    batch = make_batch(c)
    variables = init(model.FreshNet(c), batch)
    proposals = batch.gt_center[:, :3] + 0.01
    return c, batch, variables, proposals, jax.jit(functools.partial(model.refine, c))


def test_sample_image_matches_reference():
    rng = np.random.default_rng(0)
    fmap = rng.normal(size=(5, 7, 3)).astype(np.float32)
    # Two stride-2 layers over 20 x 28 pixels: cell j at 3.5 + 4 j (`feature_grid`).
    uv = np.array([[3.5, 3.5], [7.5, 3.5], [13.0, 9.5], [27.9, 19.9], [-1.0, 3.0]])
    got, inside = model.sample_image(jnp.asarray(fmap), jnp.asarray(uv), (20, 28), (2, 2))
    # (3.5, 3.5) is the centre of cell (0, 0); (7.5, 3.5) of cell (0, 1); (13, 9.5) between.
    np.testing.assert_allclose(got[0], fmap[0, 0], rtol=1e-6)
    np.testing.assert_allclose(got[1], fmap[0, 1], rtol=1e-6)
    fx, fy = (13.0 - 3.5) / 4, (9.5 - 3.5) / 4
    x0, y0, ax, ay = 2, 1, fx - 2, fy - 1
    want = (
        fmap[y0, x0] * (1 - ax) * (1 - ay)
        + fmap[y0, x0 + 1] * ax * (1 - ay)
        + fmap[y0 + 1, x0] * (1 - ax) * ay
        + fmap[y0 + 1, x0 + 1] * ax * ay
    )
    np.testing.assert_allclose(got[2], want, rtol=1e-5)
    np.testing.assert_allclose(got[3], fmap[4, 6], rtol=1e-6)  # border: clamped to the edge cell.
    np.testing.assert_array_equal(inside, [True, True, True, True, False])
    np.testing.assert_array_equal(got[4], 0.0)
    with pytest.raises(ValueError, match="feature map"):
        model.sample_image(jnp.asarray(fmap), jnp.asarray(uv), (20, 28), (2, 2, 2))


@pytest.mark.parametrize("hw", [(16, 24), (13, 19)])
def test_sampled_features_sit_where_the_convolutions_centre(hw):
    """Conv3x3 layers whose kernels pass only their centre tap carry each window's centre
    pixel through, so over an image holding each pixel's own (u, v) every feature cell holds
    its centre: sampling the map anywhere between the cells must give back uv itself (even
    and odd sizes: XLA pads a stride-2 layer (0, 1) or (1, 1))."""
    h, w = hw
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    x = jnp.asarray(np.stack([u, v], axis=-1), jnp.float32)
    strides = (2, 2, 1)
    centre = np.zeros((3, 3, 2, 2), np.float32)
    centre[1, 1] = np.eye(2)
    for s in strides:
        layer = model.Conv3x3(2, s)
        x = layer.apply({"params": {"kernel": centre, "bias": np.zeros(2, np.float32)}}, x)
    (hc, oy, sy), (wc, ox, sx) = (model.feature_grid(n, strides) for n in hw)
    assert x.shape == (hc, wc, 2)
    rng = np.random.default_rng(0)
    uv = np.stack(
        [rng.uniform(ox, ox + sx * (wc - 1), 50), rng.uniform(oy, oy + sy * (hc - 1), 50)], -1
    )
    got, inside = model.sample_image(x, jnp.asarray(uv, jnp.float32), hw, strides)
    assert bool(inside.all())
    np.testing.assert_allclose(got, uv, atol=1e-4)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("hw", [(8, 12), (7, 9)])
def test_conv3x3_equals_flax_conv(stride, hw):
    """The im2col convolution gives nn.Conv's output and gradients for the same parameters
    (odd sizes exercise XLA's asymmetric 'SAME' padding at stride 2)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (2, *hw, 3))
    ours = model.Conv3x3(5, stride)
    ref = flax.linen.Conv(5, (3, 3), strides=(stride, stride), padding="SAME")
    params = ref.init(jax.random.PRNGKey(1), x)
    params = jax.tree.map(lambda a: a + 0.1, params)  # a non-zero bias.
    got, want = ours.apply(params, x), ref.apply(params, x)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)

    def grads(net):
        return jax.grad(lambda p, x: jnp.sum(jnp.sin(net.apply(p, x))), (0, 1))(params, x)

    for a, b in zip(jax.tree.leaves(grads(ours)), jax.tree.leaves(grads(ref)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_set_abstraction_matches_reference():
    """SetAbstraction against a loop over centres: relu(W f_j + P (p_j - c) / r + b) over the
    kept neighbours (within the radius and valid; the nearest always), max pooled, then the
    LayerNorm and MLP (applied here with the module's own parameters)."""
    rng = np.random.default_rng(0)
    P, N, k, C, r = 40, 6, 5, 4, 0.3
    xyz = rng.uniform(-0.5, 0.5, (1, P, 3)).astype(np.float32)
    feats = rng.normal(size=(1, P, C)).astype(np.float32)
    valid = rng.uniform(size=(1, P)) > 0.2
    centers = xyz[:, :N]
    nbr = np.argsort(((xyz[0, None] - centers[0, :, None]) ** 2).sum(-1), axis=1)[None, :, :k]
    sa = model.SetAbstraction(r, (8, 6))
    args = (xyz, feats, valid, centers, np.ones((1, N), bool), nbr)
    v = sa.init(jax.random.PRNGKey(0), *args)
    got = np.asarray(sa.apply(v, *args))
    p = v["params"]
    w0, b0, wp = p["Dense_1"]["kernel"], p["Dense_1"]["bias"], p["Dense_0"]["kernel"]
    pooled = np.zeros((N, 8), np.float32)
    for n in range(N):
        rows = []
        for j, i in enumerate(nbr[0, n]):
            near = ((xyz[0, i] - centers[0, n]) ** 2).sum() <= r**2 and valid[0, i]
            if j == 0 or near:
                pre = feats[0, i] @ w0 + b0 + ((xyz[0, i] - centers[0, n]) / r) @ wp
                rows.append(np.maximum(pre, 0.0))
        pooled[n] = np.max(rows, axis=0)
    normed = flax.linen.LayerNorm().apply({"params": p["LayerNorm_0"]}, pooled)
    want = model.MLP((6,)).apply({"params": p["MLP_0"]}, normed)
    np.testing.assert_allclose(got[0], want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("fusion", ["concat", "add"])
def test_outputs_shapes_finite_unit_axes(fusion):
    c = tiny_config(fusion)
    batch = make_batch(c)
    net = model.FreshNet(c)
    variables = init(net, batch)
    assert set(variables) == {"params"}  # no mutable state for train.py to carry.
    out = jax.jit(lambda v, b: net.apply(v, b, train=False))(variables, batch)
    assert out.locations.shape == (2, 48, 3) and out.location_valid.shape == (2, 48)
    assert out.objectness.shape == (2, 48)
    assert out.center_offset.shape == out.log_size.shape == out.axis.shape == (2, 48, 3)
    for leaf in jax.tree.leaves(out):
        assert np.all(np.isfinite(np.asarray(leaf, np.float32)))
    np.testing.assert_allclose(jnp.linalg.norm(out.axis, axis=-1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(out.locations, batch.points[:, :48, :3])
    p = jax.nn.sigmoid(out.objectness)  # starts near the prior 0.01.
    assert 0.005 < float(p.mean()) < 0.02 and float(p.max()) < 0.1
    # The objectness head (the one 1-output Dense of the first stage) starts at the prior logit.
    heads = [m for m in variables["params"].values() if np.shape(m.get("bias", ())) == (1,)]
    assert len(heads) == 1
    prior = c.model.prior_prob
    np.testing.assert_allclose(heads[0]["bias"], [np.log(prior / (1 - prior))], rtol=1e-6)


@pytest.mark.slow  # a non-default variant; 54 s of the fast set on a slow hour of this VM
def test_detection_at_every_point():
    """With a feature propagation layer per level (`data.detection_level` 0) the locations are
    all the points, and the refiner's training candidates are the best-scoring locations of
    distinct cells of their predicted centres (`postprocess.voxel_peaks`)."""
    c = refine_config()
    c.model.fp_channels = (32, 16, 16)
    c.post.candidate_cell_m = 0.05
    batch = make_batch(c)
    net = model.FreshNet(c)
    variables = init(net, batch)
    proposals = batch.gt_center[:, :3]
    out = jax.jit(lambda v, b: net.apply(v, b, train=True, proposals=proposals))(variables, batch)
    p, n = c.data.num_points, c.model.refine.train_candidates
    assert out.locations.shape == (2, p, 3) and out.objectness.shape == (2, p)
    np.testing.assert_array_equal(out.locations, batch.points[..., :3])
    assert out.refined.centers.shape == (2, 3 + n, 3)
    centers = np.asarray(out.locations + out.center_offset)
    expected = []
    for b in range(2):  # best location per 5 cm cell, then the n best cells
        best = {}
        for i in np.flatnonzero(np.asarray(out.location_valid[b])):
            key = tuple(np.floor(centers[b, i] / 0.05).astype(int))
            if key not in best or out.objectness[b, i] > out.objectness[b, best[key]]:
                best[key] = i
        top = sorted(best.values(), key=lambda i: -float(out.objectness[b, i]))[:n]
        expected.append(centers[b, top])
    want = model.refine(c, variables["params"], batch, jnp.asarray(np.stack(expected)))
    np.testing.assert_allclose(out.refined.centers[:, 3:], want.centers, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.refined.quality[:, 3:], want.quality, rtol=1e-4, atol=1e-5)


def test_crop_patches_on_a_plane():
    h, w, f = 40, 60, 50.0
    K = jnp.array([[f, 0, 30.0], [0, f, 20.0], [0, 0, 1]])
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rgb = np.stack([4 * u, 4 * v, np.full_like(u, 100)], -1).astype(np.uint8)  # linear ramps
    depth = np.full((h, w), 2.0, np.float32)
    # The first centre projects onto the principal point, the second onto the image's left edge.
    centers = jnp.array([[0.0, 0.0, 2.0], [-30.0 / f * 2.0, 0.0, 2.0]])
    p = np.asarray(model.crop_patches(jnp.asarray(rgb), jnp.asarray(depth), K, centers, 0.16, 8))
    assert p.shape == (2, 8, 8, 7)
    g = (np.arange(8) + 0.5) / 8 * 2 - 1  # grid in units of the half patch (2 px here)
    gu, gv = np.meshgrid(g, g)  # [i, j]: row i (v), column j (u)
    want_r = 4 * (30 + 2 * gu - 0.5) / 255 - 0.5  # bilinear on a ramp: exact
    want_g = 4 * (20 + 2 * gv - 0.5) / 255 - 0.5
    np.testing.assert_allclose(p[0, ..., 0], want_r, atol=1e-5)
    np.testing.assert_allclose(p[0, ..., 1], want_g, atol=1e-5)
    np.testing.assert_allclose(p[0, ..., 3], gu, atol=1e-5)  # x offset / (patch / 2)
    np.testing.assert_allclose(p[0, ..., 4], gv, atol=1e-5)
    np.testing.assert_allclose(p[0, ..., 5], 0.0, atol=1e-6)
    np.testing.assert_array_equal(p[0, ..., 6], 1.0)
    left = gu < 0  # grid u = 2 g: outside the image for g < 0
    np.testing.assert_array_equal(p[1][left], 0.0)
    np.testing.assert_array_equal(p[1, ..., 6][~left], 1.0)
    np.testing.assert_allclose(p[1, ..., 3][~left], gu[~left], atol=1e-5)


def test_refiner_starts_at_the_proposals_and_both_entry_points_agree():
    c, batch, variables, proposals, refine = refiner_setup()
    net = model.FreshNet(c)
    assert "refiner" in variables["params"]
    out = jax.jit(lambda v, b, q: net.apply(v, b, proposals=q))(variables, batch, proposals)
    r = out.refined
    assert r.centers.shape == r.log_size.shape == r.axis.shape == (2, 3, 3)
    assert r.quality.shape == (2, 3)
    np.testing.assert_allclose(r.centers, proposals, atol=1e-6)  # zero-initialised offsets
    np.testing.assert_allclose(jnp.exp(r.log_size), c.model.size_prior_m, rtol=1e-5)
    np.testing.assert_allclose(jnp.linalg.norm(r.axis, axis=-1), 1.0, rtol=1e-5)
    alone = refine(variables["params"], batch, proposals)
    np.testing.assert_allclose(alone.axis, r.axis, rtol=1e-5, atol=1e-6)
    assert jax.eval_shape(net.apply, variables, batch).refined is None
    # Training, the first stage's best candidates follow the proposals (no gradient).
    n = c.model.refine.train_candidates
    trained = jax.eval_shape(
        lambda v: net.apply(v, batch, train=True, proposals=proposals), variables
    )
    assert trained.refined.quality.shape == (2, 3 + n)
    # The patches see the source image: changing it changes the axes.
    dark = dataclasses.replace(batch, source_rgb=batch.source_rgb // 2)
    moved = refine(variables["params"], dark, proposals)
    assert float(jnp.abs(moved.axis - r.axis).max()) > 1e-4


def test_calyx_from_heatmap_matches_reference():
    rng = np.random.default_rng(0)
    n, p, h = 3, 8, 4
    patches = rng.normal(size=(n, p, p, 7)).astype(np.float32)
    valid = rng.uniform(size=(n, p, p)) < 0.6
    valid[0, :2, :2] = False  # cell (0, 0) of patch 0 has no depth
    valid[2] = False  # patch 2 has none at all
    patches[..., 6] = valid
    patches[..., 3:6] *= valid[..., None]  # `crop_patches` zeroes points without depth
    logits = rng.normal(size=(n, h, h)).astype(np.float32) * 2
    logits[0, 0, 0] = 40.0  # the peak falls on a cell without depth: ignored
    got = np.asarray(model.calyx_from_heatmap(jnp.asarray(logits), jnp.asarray(patches)))
    for i in range(n):
        num, den = np.zeros(3), 0.0
        for a in range(h):
            for b in range(h):
                v = valid[i, 2 * a : 2 * a + 2, 2 * b : 2 * b + 2]
                if v.any():
                    pts = patches[i, 2 * a : 2 * a + 2, 2 * b : 2 * b + 2, 3:6][v]
                    num += np.exp(logits[i, a, b]) * pts.mean(0)
                    den += np.exp(logits[i, a, b])
        want = num / den if den else np.zeros(3)
        np.testing.assert_allclose(got[i], want, rtol=1e-4, atol=1e-5)
    # A sharp peak on a cell with depth returns that cell's mean point.
    logits[1, 2, 3] = 60.0
    got = model.calyx_from_heatmap(jnp.asarray(logits), jnp.asarray(patches))
    v = valid[1, 4:6, 6:8]
    np.testing.assert_allclose(got[1], patches[1, 4:6, 6:8, 3:6][v].mean(0), rtol=1e-5)
    with pytest.raises(ValueError, match="heatmap cells"):
        model.calyx_from_heatmap(jnp.zeros((1, 3, 3)), jnp.asarray(patches[:1]))


def test_refiner_calyx_keypoint_leans_the_axis_on_the_found_calyx():
    c, batch, variables, proposals, refine = refiner_setup()  # the keypoint is on by default
    params = variables["params"]

    def with_visibility(bias):
        p = jax.tree.map(lambda x: x, params)
        p["refiner"]["calyx_visible"]["bias"] = jnp.full((1,), bias)
        return refine(p, batch, proposals)

    shown, hidden = with_visibility(30.0), with_visibility(-30.0)
    assert shown.calyx.shape == (2, 3, 3) and shown.calyx_visible.shape == (2, 3)
    to_calyx = shown.calyx - shown.centers
    to_calyx /= jnp.linalg.norm(to_calyx, axis=-1, keepdims=True)
    np.testing.assert_allclose(shown.axis, to_calyx, atol=1e-5)
    # Hidden, the axis is the refiner's regressed one: the refiner without the keypoint head
    # (same parameters but the head's) gives it.
    off = refine_config()
    off.model.refine.calyx_keypoint = False
    plain = {k: v for k, v in params["refiner"].items() if not k.startswith("calyx")}
    alone = jax.jit(functools.partial(model.refine, off))({"refiner": plain}, batch, proposals)
    assert alone.calyx is None
    np.testing.assert_allclose(hidden.axis, alone.axis, atol=1e-5)
    np.testing.assert_allclose(hidden.centers, alone.centers, atol=1e-6)
    # The calyx is a mean of observed points: within the patch's reach of its proposal.
    half = 0.5 * c.model.refine.patch_m
    assert float(jnp.abs(shown.calyx - proposals).max()) <= 2 * half + 1e-6


def test_bad_fusion_is_a_value_error():
    c = tiny_config("sum")
    with pytest.raises(ValueError, match="fusion"):
        init(model.FreshNet(c), make_batch(c))


def test_image_branch_weights_round_trip(tmp_path):
    c = tiny_config()
    batch = make_batch(c)
    net = model.FreshNet(c)
    init_fn = jax.jit(net.init)
    params = init_fn(jax.random.PRNGKey(0), batch)["params"]
    other = init_fn(jax.random.PRNGKey(1), batch)["params"]
    model.save_image_branch(other, tmp_path / "cnn.msgpack")
    loaded = model.load_image_branch(params, tmp_path / "cnn.msgpack")
    for a, b in zip(
        jax.tree.leaves(loaded["image_branch"]),
        jax.tree.leaves(other["image_branch"]),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    rest = {k: v for k, v in loaded.items() if k != "image_branch"}
    for a, b in zip(
        jax.tree.leaves(rest), jax.tree.leaves({k: params[k] for k in rest}), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    small = dict(params)
    small["image_branch"] = jax.tree.map(lambda x: x[..., :4], params["image_branch"])
    with pytest.raises(ValueError, match="cnn.msgpack"):
        model.load_image_branch(small, tmp_path / "cnn.msgpack")


@pytest.mark.slow
@pytest.mark.parametrize("axis_loss,refine", [("cos", False), ("abs_cos", False), ("cos", True)])
def test_loss_decreases_on_tiny_overfit(axis_loss, refine):
    c = refine_config() if refine else tiny_config()
    c.loss.axis_loss = axis_loss
    batch = make_batch(c)
    net = model.FreshNet(c)
    params = init(net, batch)["params"]
    opt = optax.adam(3e-3)
    state = opt.init(params)
    proposals = batch.gt_center[:, :3] + 0.01 if refine else None

    @jax.jit
    def step(params, state):
        def f(p):
            out = net.apply({"params": p}, batch, train=True, proposals=proposals)
            return losses.loss_fn(out, batch, 1.0, c)

        (loss, metrics), grads = jax.value_and_grad(f, has_aux=True)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, metrics

    history = []
    for _ in range(40):
        params, state, m = step(params, state)
        history.append({k: float(v) for k, v in m.items()})
    first, last = history[0], history[-1]
    assert first["num_positive"] > 3
    assert last["loss"] < 0.65 * first["loss"]
    assert last["loss/axis"] < 0.5 * first["loss/axis"]
    assert last["loss/box"] < first["loss/box"]
    if refine:
        assert last["loss/refine_axis"] < 0.5 * first["loss/refine_axis"]
        assert last["refine_center_error_m"] < first["refine_center_error_m"]
        assert last["loss/refine_quality"] < first["loss/refine_quality"]


def test_outputs_is_a_pytree():
    leaves = jax.tree.leaves(model.Outputs(*[jnp.zeros(1)] * 6))
    assert len(leaves) == len(dataclasses.fields(model.Outputs)) - 1  # refined: None
    refined = model.Refined(*[jnp.zeros(1)] * 4)  # calyx, calyx_visible: None
    leaves = jax.tree.leaves(model.Outputs(*[jnp.zeros(1)] * 6, refined=refined))
    assert len(leaves) == 6 + 4
    refined = model.Refined(*[jnp.zeros(1)] * len(dataclasses.fields(model.Refined)))
    leaves = jax.tree.leaves(model.Outputs(*[jnp.zeros(1)] * 6, refined=refined))
    assert len(leaves) == 6 + len(dataclasses.fields(model.Refined))
