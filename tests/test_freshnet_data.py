"""Tests of freshnet_jax.data: back-projection, sampling, neighbourhoods, augmentation, batching."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from freshnet_jax import data
from freshnet_jax.geometry import rotation_from_axis
from freshnet_jax.model import default_model_config
from orchard.dataset import read_dataset
from tests.tiny_dataset import write_tiny


def small_config():
    c = default_model_config()
    c.data.update(num_points=40, image_size=(3, 4), max_labels=3, max_depth_m=10.0)
    c.model.update(sa_centers=(16, 8, 4), sa_neighbors=(4, 4, 2))
    c.model.refine.enabled = False
    return c


def test_backproject_hand_computed():
    depth = np.array([[2.0, 0.0, 1.0], [4.0, 3.0, 0.5]])
    K = np.array([[2.0, 0.0, 1.5], [0.0, 3.0, 1.0], [0.0, 0.0, 1.0]])
    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    xyz, colors, valid = data.backproject(depth, K, rgb, min_depth=0.6, max_depth=3.5)
    # Pixel (row 0, col 0): centre (0.5, 0.5), z = 2 -> x = (0.5 - 1.5) / 2 * 2, y = -0.5 / 3 * 2.
    np.testing.assert_allclose(xyz[0], [-1.0, -1.0 / 3.0, 2.0])
    # Pixel (row 1, col 2): centre (2.5, 1.5), z = 0.5.
    np.testing.assert_allclose(xyz[5], [0.25, 0.5 / 3.0 * 0.5, 0.5])
    np.testing.assert_array_equal(valid, [True, False, True, False, True, False])
    np.testing.assert_allclose(colors[4], np.array([12, 13, 14]) / 255.0)
    # Projection with K gives back the pixel centres.
    uv = xyz[valid] @ K.T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], [[0.5, 0.5], [2.5, 0.5], [1.5, 1.5]])


def test_neighborhoods_match_brute_force():
    c = small_config()
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(40, 3))
    valid = np.arange(40) < 30
    nb = data.neighborhoods(xyz, valid, c)
    assert [a.shape for a in nb["neighbors"]] == [(16, 4), (8, 4), (4, 2)]
    assert [a.shape for a in nb["interp"]] == [(16, 3), (8, 3)]
    d = np.linalg.norm(xyz[:16, None] - xyz[None, :30], axis=-1)
    np.testing.assert_array_equal(nb["neighbors"][0], np.argsort(d, axis=1)[:, :4])
    d = np.linalg.norm(xyz[:16, None] - xyz[None, :8], axis=-1)
    np.testing.assert_array_equal(nb["interp"][0], np.argsort(d, axis=1)[:, :3])


def test_neighborhoods_down_to_the_points():
    """A third feature propagation layer detects at every point: its 3-NN among the level-1
    centres join `interp` first; more layers than levels is an error naming the fields."""
    c = small_config()
    c.model.fp_channels = (8, 8, 8)
    assert data.detection_level(c) == 0
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(40, 3))
    valid = np.arange(40) < 30
    nb = data.neighborhoods(xyz, valid, c)
    assert [a.shape for a in nb["interp"]] == [(40, 3), (16, 3), (8, 3)]
    d = np.linalg.norm(xyz[:, None] - xyz[None, :16], axis=-1)
    np.testing.assert_array_equal(nb["interp"][0], np.argsort(d, axis=1)[:, :3])
    c.model.fp_channels = (8, 8, 8, 8)
    with pytest.raises(ValueError, match="fp_channels"):
        data.neighborhoods(xyz, valid, c)


def ellipsoid_sample(seed=0):
    """Three fruits: points on ellipsoids inscribed in their boxes (distinct extents, so a wrong
    rotation leaves points outside), one calyx point each, colours from a smooth image."""
    rng = np.random.default_rng(seed)
    hi, wi = 60, 80
    K = np.array([[70.0, 0.0, 41.0], [0.0, 66.0, 29.0], [0.0, 0.0, 1.0]])
    centers = np.array([[0.12, -0.05, 1.6], [-0.2, 0.1, 2.2], [0.02, 0.15, 1.4]])
    axes = rng.normal(size=(3, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotations = rotation_from_axis(axes)
    sizes = np.array([[0.10, 0.06, 0.04], [0.09, 0.07, 0.05], [0.08, 0.05, 0.07]])
    points, fruit, calyx = [], [], []
    for m in range(3):
        d = rng.normal(size=(30, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        local = np.concatenate([d, [[1.0, 0.0, 0.0]]]) * sizes[m] / 2 * 0.98
        points.append(centers[m] + local @ rotations[m].T)
        fruit += [m] * 31
        calyx.append(len(fruit) - 1)
    xyz = np.concatenate(points)
    v, u = np.meshgrid(np.arange(hi) + 0.5, np.arange(wi) + 0.5, indexing="ij")
    image = np.stack([u / wi, v / hi, 0.5 + 0.4 * np.sin(u / 9.0)], axis=-1).astype(np.float32)
    uv = xyz @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    colors = image[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    sample = dict(
        points=np.concatenate([xyz, colors], 1).astype(np.float32),
        point_valid=np.ones(len(xyz), bool),
        image=image,
        K_image=K.astype(np.float32),
        gt_center=centers.astype(np.float32),
        gt_size=sizes.astype(np.float32),
        gt_rotation=rotations.astype(np.float32),
        gt_axis=axes.astype(np.float32),
        gt_occlusion=np.zeros(3, np.float32),
        gt_valid=np.ones(3, bool),
        gt_calyx_visible=np.ones(3, bool),
        gt_calyx=xyz[calyx].astype(np.float32),
    )
    return sample, np.array(fruit), np.array(calyx)


def test_calyx_points_recover_the_calyx_from_its_pixel():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
    center = np.array([[0.1, -0.05, 1.5], [0.0, 0.0, 2.0], [-0.2, 0.1, 1.2], [0.0, 0.0, 1.0]])
    axis = np.array([[0.0, 1.0, 0.0], [0.6, 0.0, -0.8], [-0.2, 0.1, 1.2], [0.0, 0.8, -0.6]])
    axis[2] += [0.05, 0.0, 0.0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    size = np.array([[0.08, 0.07, 0.07], [0.09, 0.08, 0.08], [0.07, 0.07, 0.07], [0.08] * 3])
    calyx = center + [[0.037], [0.04], [0.03], [0.036]] * axis
    uv = calyx @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    got = data.calyx_points(center, axis, size, uv, K)
    np.testing.assert_allclose(got[[0, 1, 3]], calyx[[0, 1, 3]], atol=1e-9)
    # Fruit 2's axis runs along its ray (2.3 deg off): the box's half extent stands in, and
    # its pixel is the calyx's to within 0.1 px.
    np.testing.assert_allclose(got[2], center[2] + 0.035 * axis[2], atol=1e-12)
    p = got[2] @ K.T
    np.testing.assert_allclose(p[:2] / p[2], uv[2], atol=0.1)
    # A pixel whose ray passes the axis line behind the centre clips to the centre.
    behind = (center[0] - 0.03 * axis[0]) @ K.T
    got = data.calyx_points(center[:1], axis[:1], size[:1], behind[None, :2] / behind[2], K)
    np.testing.assert_allclose(got, center[:1], atol=1e-12)
    # One past the box's end (6 cm out on a box 8 cm long) clips to the end, inside the box.
    beyond = (center[0] + 0.06 * axis[0]) @ K.T
    got = data.calyx_points(center[:1], axis[:1], size[:1], beyond[None, :2] / beyond[2], K)
    np.testing.assert_allclose(got, center[:1] + 0.04 * axis[:1], atol=1e-12)


def bilinear(image, uv):
    """Reference bilinear lookup at continuous pixel coordinates (centres at +0.5)."""
    f = uv - 0.5
    x0, y0 = np.floor(f[:, 0]).astype(int), np.floor(f[:, 1]).astype(int)
    ax, ay = (f[:, 0] - x0)[:, None], (f[:, 1] - y0)[:, None]
    top = image[y0, x0] * (1 - ax) + image[y0, x0 + 1] * ax
    bottom = image[y0 + 1, x0] * (1 - ax) + image[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bottom * ay


@pytest.mark.parametrize("flip_prob", [0.0, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_augment_keeps_points_in_boxes_axes_at_calyces_and_image_consistent(flip_prob, seed):
    c = default_model_config()
    c.augment.update(
        rotate_deg=40.0, flip_prob=flip_prob, scale_min=0.7, scale_max=1.3, jitter_m=0.0,
        brightness=0.0,
    )  # fmt: skip
    sample, fruit, calyx = ellipsoid_sample(seed)
    out = data.augment(sample, np.random.default_rng(seed), c)
    assert not np.allclose(out["points"][:, :3], sample["points"][:, :3])
    xyz = out["points"][:, :3].astype(np.float64)
    for m in range(3):
        R = out["gt_rotation"][m].astype(np.float64)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(R[:, 0], out["gt_axis"][m], atol=1e-6)
        # The labels' canonical roll of the axis they now have (as the network's boxes).
        np.testing.assert_allclose(R, rotation_from_axis(out["gt_axis"][m]), atol=1e-5)
        local = (xyz[fruit == m] - out["gt_center"][m]) @ R
        assert np.all(np.abs(local) <= out["gt_size"][m] / 2 + 1e-5)
        np.testing.assert_allclose(out["gt_calyx"][m], xyz[calyx[m]], atol=1e-6)
        to_calyx = xyz[calyx[m]] - out["gt_center"][m]
        to_calyx /= np.linalg.norm(to_calyx)
        np.testing.assert_allclose(to_calyx, out["gt_axis"][m], atol=1e-5)
    # The image moved with the points: the point colours are found at their new projections.
    uv = xyz @ out["K_image"].T
    uv = uv[:, :2] / uv[:, 2:]
    np.testing.assert_allclose(bilinear(out["image"], uv), out["points"][:, 3:], atol=0.03)
    assert np.array_equal(out["gt_valid"], sample["gt_valid"])


@pytest.mark.parametrize("flip_prob", [0.0, 1.0])
def test_augment_moves_the_refiners_source_with_the_points(flip_prob):
    """Points back-projected from a smooth depth image stay where the augmented source RGB-D
    shows them: its depth at their projection is their z, its colour their colour."""
    c = default_model_config()
    c.augment.update(
        rotate_deg=30.0, flip_prob=flip_prob, scale_min=0.8, scale_max=1.2, jitter_m=0.0,
        brightness=0.0,
    )  # fmt: skip
    hs, ws = 50, 70
    Ks = np.array([[60.0, 0.0, 36.0], [0.0, 58.0, 24.0], [0.0, 0.0, 1.0]])
    v, u = np.meshgrid(np.arange(hs) + 0.5, np.arange(ws) + 0.5, indexing="ij")
    depth = (1.5 + 0.2 * np.sin(u / 15.0) + 0.1 * v / hs).astype(np.float32)
    rgb = np.stack([3 * u, 4 * v, 120 + 0 * u], -1).astype(np.uint8)
    xyz, colors, _ = data.backproject(depth, Ks, rgb)
    rng = np.random.default_rng(0)
    inner = np.flatnonzero(((u > 15) & (u < ws - 15) & (v > 12) & (v < hs - 12)).reshape(-1))
    pick = rng.choice(inner, 60, replace=False)
    sample, _, _ = ellipsoid_sample()
    sample.update(
        points=np.concatenate([xyz[pick], colors[pick]], 1).astype(np.float32),
        point_valid=np.ones(60, bool),
        source_rgb=rgb,
        source_depth=depth,
        K_source=Ks.astype(np.float32),
    )
    for seed in range(3):
        out = data.augment(sample, np.random.default_rng(seed), c)
        p = out["points"][:, :3].astype(np.float64)
        uv = p @ out["K_source"].astype(np.float64).T
        uv = uv[:, :2] / uv[:, 2:]
        iu, iv = np.floor(uv).astype(int).T
        got = out["source_depth"][iv, iu]
        # nearest-pixel lookup: within the depth change across one pixel (< 1.5 mm here)
        np.testing.assert_allclose(got, p[:, 2], atol=0.006 * p[:, 2].max())
        colour = out["source_rgb"][iv, iu] / 255.0
        np.testing.assert_allclose(colour, out["points"][:, 3:], atol=0.04)


def test_source_canvas_keeps_resolution_and_shrinks_only_larger_images():
    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]])
    rgb = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    depth = rng.uniform(1, 2, (30, 40)).astype(np.float32)
    s = data._source(rgb, depth, K, (50, 60))
    np.testing.assert_array_equal(s["source_rgb"][:30, :40], rgb)
    np.testing.assert_array_equal(s["source_depth"][:30, :40], depth)
    assert not s["source_rgb"][30:].any() and not s["source_depth"][:, 40:].any()
    np.testing.assert_allclose(s["K_source"], K)
    big = data._source(np.repeat(np.repeat(rgb, 2, 0), 2, 1), np.kron(depth, np.ones((2, 2))),
                       K * [[2], [2], [1]], (40, 90))  # fmt: skip
    # 60 x 80 into 40 x 90: shrunk by 2/3 to 40 x 53
    np.testing.assert_allclose(big["K_source"][0], K[0] * 2 * 53 / 80, rtol=1e-6)
    np.testing.assert_allclose(big["K_source"][1], K[1] * 2 * 40 / 60, rtol=1e-6)
    assert big["source_depth"][:, :53].all() and not big["source_depth"][:, 53:].any()


def test_augment_flip_reflects_x_and_principal_point():
    c = default_model_config()
    c.augment.update(rotate_deg=0.0, flip_prob=1.0, scale_min=1.0, scale_max=1.0)
    c.augment.update(jitter_m=0.0, brightness=0.0)
    sample, _, _ = ellipsoid_sample()
    out = data.augment(sample, np.random.default_rng(0), c)
    np.testing.assert_allclose(out["points"][:, 0], -sample["points"][:, 0], atol=1e-6)
    np.testing.assert_allclose(out["gt_axis"][:, 1:], sample["gt_axis"][:, 1:])
    assert out["K_image"][0, 2] == pytest.approx(80 - 41.0)
    np.testing.assert_array_equal(out["image"], sample["image"][:, ::-1])


def test_mirror_batch_is_augments_flip():
    """The flip test's mirror (jit-able, on a batch) and augment's flip are one convention."""
    c = default_model_config()
    c.augment.update(rotate_deg=0.0, flip_prob=1.0, scale_min=1.0, scale_max=1.0)
    c.augment.update(jitter_m=0.0, brightness=0.0)
    sample, _, _ = ellipsoid_sample()
    rng = np.random.default_rng(1)
    sample.update(
        neighbors=(rng.integers(0, 93, (8, 4)).astype(np.int32),),
        interp=(),
        source_rgb=rng.integers(0, 255, (50, 70, 3), dtype=np.uint8),
        source_depth=rng.uniform(1.0, 2.0, (50, 70)).astype(np.float32),
        K_source=np.array([[60.0, 0.0, 36.0], [0.0, 58.0, 24.5], [0.0, 0.0, 1.0]], np.float32),
    )
    flipped = data.collate([data.augment(sample, np.random.default_rng(0), c)])
    mirrored = jax.jit(data.mirror_batch)(data.collate([sample]))
    for k in data.BATCH_FIELDS:
        for a, b in zip(jax.tree.leaves(getattr(mirrored, k)), jax.tree.leaves(getattr(flipped, k)),
                        strict=True):  # fmt: skip
            np.testing.assert_allclose(np.asarray(a), b, atol=1e-6, err_msg=k)
    assert float(jnp.abs(mirrored.points[..., 0] + sample["points"][:, 0]).max()) == 0.0


def test_augment_jitter_and_brightness():
    c = default_model_config()
    c.augment.update(rotate_deg=0.0, flip_prob=0.0, scale_min=1.0, scale_max=1.0)
    c.augment.update(jitter_m=0.002, brightness=0.2)
    sample, _, _ = ellipsoid_sample()
    out = data.augment(sample, np.random.default_rng(3), c)
    moved = out["points"][:, :3] - sample["points"][:, :3]
    assert 0.001 < moved.std() < 0.003
    gain = out["image"] / np.maximum(sample["image"], 1e-6)
    ok = sample["image"] > 0.1
    assert np.ptp(gain[ok & (out["image"] < 0.99)]) < 1e-4
    g = float(np.median(gain[ok & (out["image"] < 0.99)]))
    assert 0.8 <= g <= 1.2 and abs(g - 1.0) > 1e-3  # a real gain within brightness = 0.2
    # The points' colours take the same gain as the image.
    want = np.clip(sample["points"][:, 3:] * g, 0.0, 1.0)
    np.testing.assert_allclose(out["points"][:, 3:], want, atol=1e-4)
    np.testing.assert_array_equal(out["gt_center"], sample["gt_center"])


def test_load_sample_and_batches(tmp_path):
    specs = [
        (f"s{i}", "train" if i < 5 else "val", 1 if i < 5 else 3, [0.1, 0.9]) for i in range(6)
    ]
    written = write_tiny(tmp_path / "ds", specs)
    ds = read_dataset(tmp_path / "ds")
    c = small_config()
    c.data.max_occlusion = 0.5
    s = data.load_sample(ds, ds.sample("s0"), c)
    _, depth, K, _, _ = written["s0"]
    n_valid = np.count_nonzero((depth >= c.data.min_depth_m) & (depth <= 10.0))
    assert s["point_valid"].sum() == min(40, n_valid)
    assert not s["point_valid"][s["point_valid"].sum() :].any()
    assert s["image"].shape == (3, 4, 3) and s["image"].dtype == np.float32
    np.testing.assert_allclose(s["K_image"][0], K[0] * 0.5, rtol=1e-6)
    np.testing.assert_allclose(s["K_image"][1], K[1] * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(s["gt_valid"], [True, False, False])  # the 0.9 one is read out.
    assert s["source_rgb"] is None
    c.model.refine.enabled = True
    c.data.source_size = (8, 8)
    r = data.load_sample(ds, ds.sample("s0"), c)
    h, w = depth.shape
    assert r["source_rgb"].shape == (8, 8, 3) and r["source_depth"].dtype == np.float32
    np.testing.assert_allclose(r["source_depth"][:h, :w], depth, atol=1e-3)  # depth PNGs: mm
    c.model.refine.enabled = False
    c.data.batch_size = 2
    got = list(
        data.batches(ds, "train", c, seed=0, augment=True, shuffle=True, drop_remainder=True)
    )
    assert len(got) == 2
    b = got[0]
    assert b.points.shape == (2, 40, 6) and b.gt_rotation.shape == (2, 3, 3, 3)
    assert b.neighbors[0].shape == (2, 16, 4) and b.interp[1].shape == (2, 8, 3)
    rest = list(data.batches(ds, "train", c, 0, augment=False, shuffle=False, drop_remainder=False))
    assert [len(x.points) for x in rest] == [2, 2, 1]
    again = list(data.batches(ds, "train", c, 0, augment=True, shuffle=True, drop_remainder=True))
    np.testing.assert_array_equal(again[1].points, got[1].points)


def test_labels_over_cap_counts_what_pad_labels_drops(tmp_path):
    """max_labels=3: a train sample with 5 labels read (one more is over max_occlusion) loses 2,
    the least occluded 3 kept; one with 3 loses none; each split is counted on its own."""
    specs = [
        ("a", "train", 1, [0.5, 0.1, 0.7, 0.3, 0.2, 0.95]),
        ("b", "train", 1, [0.1, 0.2, 0.3]),
        ("c", "val", 3, [0.1] * 6),
    ]
    write_tiny(tmp_path / "ds", specs)
    ds = read_dataset(tmp_path / "ds")
    c = small_config()
    c.data.max_occlusion = 0.9
    assert data.labels_over_cap(ds, "train", c) == (1, 2)
    s = data.load_sample(ds, ds.sample("a"), c)
    np.testing.assert_allclose(s["gt_occlusion"], [0.1, 0.2, 0.3])
    c.data.max_occlusion = None
    assert data.labels_over_cap(ds, "train", c) == (1, 3)
    assert data.labels_over_cap(ds, "val", c) == (1, 3)


def test_sample_cache_keeps_to_its_budget(tmp_path):
    specs = [(f"s{i}", "train", 1, [0.1]) for i in range(6)]
    write_tiny(tmp_path / "ds", specs)
    ds = read_dataset(tmp_path / "ds")
    c = small_config()
    c.data.batch_size = 2
    one = data._nbytes(data.load_sample(ds, ds.sample("s0"), c))
    data._CACHE.clear()
    c.data.cache_mb = 2.5 * one / 2**20  # room for two samples
    first = list(data.batches(ds, "train", c, 0, augment=False, shuffle=False, drop_remainder=True))
    assert len(data._CACHE) == 2 and sum(n for _, n in data._CACHE.values()) == 2 * one
    again = list(data.batches(ds, "train", c, 0, augment=False, shuffle=False, drop_remainder=True))
    for a, b in zip(first, again, strict=True):  # evicted samples are loaded again, the same
        np.testing.assert_array_equal(a.points, b.points)
    c.data.cache_mb = 0.5 * one / 2**20  # a sample larger than the budget is not kept
    data._CACHE.clear()
    list(data.batches(ds, "train", c, 0, augment=False, shuffle=False, drop_remainder=True))
    assert not data._CACHE


def test_a_depth_image_of_another_size_is_named(tmp_path):
    """The reader checks image and depth against samples.jsonl's size (so they agree)."""
    write_tiny(tmp_path / "ds", [("s0", "train", 1, [0.1])])
    ds = read_dataset(tmp_path / "ds")
    sample = ds.sample("s0")
    depth = cv2.imread(str(tmp_path / "ds" / sample.depth), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(tmp_path / "ds" / sample.depth), np.pad(depth, ((0, 1), (0, 0))))
    with pytest.raises(
        ValueError, match=r"ds/depth/s0.png: expected uint16 6x8, got uint16 \(7, 8\)"
    ):
        data.load_sample(ds, sample, small_config())
