"""FreshNet inputs: RGB-D -> coloured point cloud, image resizing, augmentation and batching.

Datasets are read only through `orchard.dataset.read_dataset` (DESIGN.md "Dataset on disk").
One sample becomes a dict of numpy arrays (unbatched, see `load_sample`), `augment` transforms
points, image and labels together, `collate` stacks samples into a `Batch` and `batches`
iterates over a split. Camera frame: OpenCV (x right, y down, z forward), metres; pixel centres
at +0.5.

Ground truth carries ALL labels of a sample, up to `config.data.max_labels` (beyond it the most
occluded are dropped and train as background; `labels_over_cap` counts them, and
training warns when there are any; evaluation always reads every label). The training
occlusion limit is applied in the loss as a mask, gt_valid & (gt_occlusion <= limit), so that
several models with different limits can share one batch. `config.data.max_occlusion` is the
occlusion limit applied when reading (1.0 keeps every label).
"""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from collections.abc import Iterator

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from freshnet_jax import geometry

BATCH_FIELDS = (
    "points",
    "point_valid",
    "image",
    "K_image",
    "gt_center",
    "gt_size",
    "gt_rotation",
    "gt_axis",
    "gt_occlusion",
    "gt_valid",
    "gt_calyx_visible",
    "gt_calyx",
    "neighbors",
    "interp",
    "source_rgb",
    "source_depth",
    "K_source",
)
MIRROR = np.array([-1.0, 1.0, 1.0], np.float32)  # x -> -x: the camera frame mirrored left-right


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """A batch of B samples with P points and up to M labels each (numpy or jax arrays).

    Attributes:
      points: [B, P, 6] xyz (camera frame, metres) + rgb in [0, 1].
      point_valid: [B, P] bool, False for padding.
      image: [B, Hi, Wi, 3] float32 RGB in [0, 1], resized for the image branch.
      K_image: [B, 3, 3] intrinsics of the resized image.
      gt_center: [B, M, 3] box centres.
      gt_size: [B, M, 3] full box extents along the box axes.
      gt_rotation: [B, M, 3, 3] box axes as columns, first column = fruit axis.
      gt_axis: [B, M, 3] unit fruit axes (centre -> calyx).
      gt_occlusion: [B, M] occlusion rate in [0, 1].
      gt_valid: [B, M] bool, a label is present.
      gt_calyx_visible: [B, M] bool.
      gt_calyx: [B, M, 3] calyx points, camera frame (`calyx_points`).
      neighbors: tuple over levels l = 1..L of [B, N_l, k_l] int32: the k_l nearest valid
        points of level l - 1 (level 0 = all P points) to each level-l centre, nearest first.
        Level-l centres are the first N_l points (points are in random order, valid first).
      interp: tuple over l = D..L-1 of [B, N_l, 3] int32: the 3 nearest level-(l + 1) centres
        of each level-l centre (feature propagation down to the detection level
        D = L - len(model.fp_channels); N_0 = P).
      source_rgb: [B, Hs, Ws, 3] uint8, source_depth: [B, Hs, Ws] float32 metres (0 = none),
        K_source: [B, 3, 3]: the RGB-D at full resolution on a config.data.source_size canvas
        (`_source`), which the refiner crops (model.refine.enabled; None otherwise).
    """

    points: jax.Array
    point_valid: jax.Array
    image: jax.Array
    K_image: jax.Array
    gt_center: jax.Array
    gt_size: jax.Array
    gt_rotation: jax.Array
    gt_axis: jax.Array
    gt_occlusion: jax.Array
    gt_valid: jax.Array
    gt_calyx_visible: jax.Array
    gt_calyx: jax.Array
    neighbors: tuple
    interp: tuple
    source_rgb: jax.Array | None = None
    source_depth: jax.Array | None = None
    K_source: jax.Array | None = None


def backproject(depth, K, rgb=None, min_depth=0.0, max_depth=np.inf):
    """Depth image -> camera-frame points of every pixel (pixel centres at +0.5).

    depth: [H, W] metres (0 = none); K: [3, 3]; rgb: optional [H, W, 3] uint8.
    Returns (xyz [H*W, 3], rgb [H*W, 3] in [0, 1] (zeros without rgb), valid [H*W] bool where
    min_depth <= depth <= max_depth and depth > 0). Skew in K is honoured.
    """
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    z = depth.astype(np.float64).reshape(-1)
    u, v = u.reshape(-1), v.reshape(-1)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    xyz = np.stack([x * z, y * z, z], axis=-1)
    valid = (z > 0) & (z >= min_depth) & (z <= max_depth)
    colors = np.zeros((h * w, 3)) if rgb is None else rgb.reshape(-1, 3) / 255.0
    return xyz, colors, valid


def _knn_indices(points, valid, queries, k):
    """Indices [Q, k] of the k nearest valid `points` [N, 3] to `queries` [Q, 3] (nearest first;
    repeats the farthest found when fewer than k are valid; zeros when none is)."""
    ids = np.flatnonzero(valid)
    if len(ids) == 0:
        return np.zeros((len(queries), k), np.int32)
    _, nn = cKDTree(points[ids]).query(queries, k=min(k, len(ids)))
    nn = nn.reshape(len(queries), -1)
    nn = np.concatenate([nn, np.repeat(nn[:, -1:], k - nn.shape[1], axis=1)], axis=1)
    return ids[nn].astype(np.int32)


def neighborhoods(xyz, valid, config) -> dict:
    """The point backbone's grouping, computed here in numpy (see `Batch.neighbors`).

    xyz: [P, 3], valid: [P] bool (valid points first) -> dict(neighbors=tuple of [N_l, k_l],
    interp=tuple of [N_l, 3] for l = D..L-1, D = `detection_level(config)`). Level-l centres
    are the first N_l = config.model.sa_centers[l-1] points (N_0 = P); k-NN and the 3-NN of
    feature propagation are exact (scipy cKDTree). Rotations, flips and scaling of `augment`
    leave these neighbourhoods unchanged.
    """
    centers = list(config.model.sa_centers)
    sizes = [len(xyz)] + centers
    if any(a < b for a, b in zip(sizes, sizes[1:], strict=False)):
        raise ValueError(f"model.sa_centers {centers} must not increase nor exceed {len(xyz)}")
    neighbors = [
        _knn_indices(xyz[: sizes[level - 1]], valid[: sizes[level - 1]], xyz[: sizes[level]], k)
        for level, k in enumerate(config.model.sa_neighbors, start=1)
    ]
    interp = [
        _knn_indices(xyz[: sizes[level + 1]], valid[: sizes[level + 1]], xyz[: sizes[level]], 3)
        for level in range(detection_level(config), len(centers))
    ]
    return dict(neighbors=tuple(neighbors), interp=tuple(interp))


def detection_level(config) -> int:
    """The point level whose points are the detection locations: L - len(model.fp_channels)
    (one feature propagation layer per level down from the coarsest, L = len(sa_centers)); 0
    detects at every sampled point, 1 at the first set abstraction's centres."""
    level = len(config.model.sa_centers) - len(config.model.fp_channels)
    if level < 0:
        raise ValueError(
            f"model.fp_channels {tuple(config.model.fp_channels)}: at most one layer per level "
            f"of model.sa_centers {tuple(config.model.sa_centers)} (and one to the points)"
        )
    return level


def _sample_seed(sample_id: str, seed: int) -> int:
    return zlib.crc32(f"{seed}:{sample_id}".encode())


def calyx_points(center, axis, size, calyx_uv, K) -> np.ndarray:
    """Camera-frame calyx points [L, 3] of labels (center [L, 3], unit axis [L, 3], size
    [L, 3], calyx_uv [L, 2] pixel, pixel centres at +0.5; K [3, 3]): the point c + t a of each
    fruit's axis line nearest the ray through its calyx pixel (the calyx lies on both), t
    clipped to [0, size[:, 0] / 2], the centre to the box's end (the box is symmetric about
    the centre, its half extent along the axis the fruit's farthest point). Where the ray is
    within 10 degrees of the line's direction (the calyx faces the camera or away; its pixel
    then hardly depends on t) t = size[:, 0] / 2."""
    c, a = np.asarray(center, np.float64), np.asarray(axis, np.float64)
    uv = np.asarray(calyx_uv, np.float64).reshape(-1, 2)
    ray = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    b = np.sum(a * ray, 1)
    denom = 1.0 - b**2
    t = (b * np.sum(ray * c, 1) - np.sum(a * c, 1)) / np.maximum(denom, 1e-12)
    extent = np.asarray(size, np.float64).reshape(-1, 3)[:, 0]
    t = np.where(denom > np.sin(np.radians(10.0)) ** 2, np.clip(t, 0.0, extent / 2), extent / 2)
    return c + t[:, None] * a


def _pad_labels(labels, max_labels: int, K) -> dict:
    """Labels (L instances) of an image with intrinsics K [3, 3] -> gt_* arrays padded to
    M = max_labels. When L > M the M least occluded labels are kept."""
    order = np.argsort(np.asarray(labels.occlusion), kind="stable")[:max_labels]
    n = len(order)
    out = dict(
        gt_center=np.zeros((max_labels, 3), np.float32),
        gt_size=np.ones((max_labels, 3), np.float32) * 0.05,
        gt_rotation=np.tile(np.eye(3, dtype=np.float32), (max_labels, 1, 1)),
        gt_axis=np.tile(np.array([1.0, 0.0, 0.0], np.float32), (max_labels, 1)),
        gt_occlusion=np.ones((max_labels,), np.float32),
        gt_valid=np.zeros((max_labels,), bool),
        gt_calyx_visible=np.zeros((max_labels,), bool),
        gt_calyx=np.zeros((max_labels, 3), np.float32),
    )
    out["gt_center"][:n] = np.asarray(labels.center)[order]
    out["gt_size"][:n] = np.asarray(labels.size)[order]
    out["gt_rotation"][:n] = np.asarray(labels.rotation)[order]
    out["gt_axis"][:n] = np.asarray(labels.axis)[order]
    out["gt_occlusion"][:n] = np.asarray(labels.occlusion)[order]
    out["gt_valid"][:n] = True
    out["gt_calyx_visible"][:n] = np.asarray(labels.calyx_visible, bool)[order]
    calyx = calyx_points(labels.center, labels.axis, labels.size, labels.calyx_uv, K)
    out["gt_calyx"][:n] = calyx.reshape(-1, 3)[order]
    return out


def labels_over_cap(dataset, split: str, config) -> tuple[int, int]:
    """(samples, labels): how many samples of `split` have more labels (read at
    config.data.max_occlusion) than config.data.max_labels, and how many labels `_pad_labels`
    drops from them in all. Dropped labels train as background."""
    limit = 1.0 if config.data.max_occlusion is None else config.data.max_occlusion
    counts = [np.sum(dataset.occlusion(s) <= limit) for s in dataset.split(split)]
    over = [int(n) - config.data.max_labels for n in counts if n > config.data.max_labels]
    return len(over), sum(over)


def _source(rgb, depth, K, size) -> dict:
    """The refiner's RGB-D: the image at its own resolution in the top-left corner of a
    size = (Hs, Ws) canvas (shrunk to fit, keeping its aspect, only when larger), zeros around
    it (no depth there). -> dict(source_rgb, source_depth, K_source)."""
    hs, ws = size
    h, w = depth.shape
    scale = min(1.0, hs / h, ws / w)
    if scale < 1.0:
        wn, hn = max(1, round(w * scale)), max(1, round(h * scale))
        rgb = cv2.resize(rgb, (wn, hn), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth.astype(np.float32), (wn, hn), interpolation=cv2.INTER_NEAREST)
        K = np.diag([wn / w, hn / h, 1.0]) @ K
        h, w = hn, wn
    out = dict(
        source_rgb=np.zeros((hs, ws, 3), np.uint8),
        source_depth=np.zeros((hs, ws), np.float32),
        K_source=np.asarray(K, np.float32),
    )
    out["source_rgb"][:h, :w] = rgb
    out["source_depth"][:h, :w] = depth
    return out


def load_sample(dataset, sample, config) -> dict:
    """One sample as a dict of numpy arrays (unbatched; keys = BATCH_FIELDS, shapes of `Batch`
    without B). Points: `config.data.num_points` pixels drawn without replacement, in random
    order, from those with depth in [min_depth_m, max_depth_m] (a fixed draw per sample id and
    config.data.seed; padded at the end with invalid points when there are fewer); their
    `neighborhoods`. The refiner's source RGB-D when model.refine.enabled. Labels: read with
    the occlusion limit config.data.max_occlusion (None or 1.0 keeps all), then padded to
    config.data.max_labels."""
    dc = config.data
    rgb = dataset.image(sample)
    depth = dataset.depth(sample)
    K = np.asarray(sample.K, np.float64)
    xyz, colors, valid = backproject(depth, K, rgb, dc.min_depth_m, dc.max_depth_m)
    rng = np.random.default_rng(_sample_seed(str(sample.id), dc.seed))
    candidates = np.flatnonzero(valid)
    p = dc.num_points
    chosen = rng.choice(candidates, size=min(p, len(candidates)), replace=False)
    points = np.zeros((p, 6), np.float32)
    points[: len(chosen), :3] = xyz[chosen]
    points[: len(chosen), 3:] = colors[chosen]
    point_valid = np.arange(p) < len(chosen)

    hi, wi = dc.image_size
    h, w = depth.shape
    image = cv2.resize(rgb, (wi, hi), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    K_image = np.diag([wi / w, hi / h, 1.0]) @ K

    labels = dataset.labels(sample, dc.max_occlusion)
    out = dict(points=points, point_valid=point_valid, image=image)
    out.update(source_rgb=None, source_depth=None, K_source=None)
    if config.model.refine.enabled:
        out.update(_source(rgb, depth, K, dc.source_size))
    out.update(neighborhoods(points[:, :3], point_valid, config))
    out["K_image"] = K_image.astype(np.float32)
    out.update(_pad_labels(labels, dc.max_labels, K))
    return out


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _warp_image(image, H, interpolation=cv2.INTER_LINEAR):
    """image [Hi, Wi, ...] resampled so that the pixel at continuous position H @ x (pixel
    centres at +0.5) shows what was at x; H is an affine 3x3. Outside: zeros."""
    to_cv = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]])
    M = to_cv @ H @ np.linalg.inv(to_cv)
    hi, wi = image.shape[:2]
    return cv2.warpAffine(
        image, M[:2], (wi, hi), flags=interpolation, borderMode=cv2.BORDER_CONSTANT
    )


def augment(sample: dict, rng: np.random.Generator, config) -> dict:
    """Random augmentation of one sample dict, transforming points, image and labels together.

    In order: rotation by U(-rotate_deg, rotate_deg) about the camera z axis (points, boxes,
    axes and calyces rotate, box rotations taking the canonical roll of the rotated axes as the
    labels do, the same boxes for their square cross-sections; the image is warped by K R K^-1
    so that projections stay consistent); a horizontal flip with probability flip_prob (x -> -x,
    the image mirrored, cx -> Wi - cx; a box rotation S R is a reflection, so its third column
    is negated to stay right-handed with the reflected axis first, which is again the canonical
    roll); scaling about the camera centre by
    U(scale_min, scale_max) (points, centres, calyces and sizes scale, the image is unchanged
    since projections are); Gaussian xyz jitter of jitter_m; brightness scaling
    U(1 - b, 1 + b) of point colours and image.
    The refiner's source RGB-D, when present, is warped and mirrored as the image (depth by
    nearest neighbour) and its depths scaled. Point order, and so `neighborhoods`, is
    preserved. Returns a new dict; the input is not modified.
    """
    ac = config.augment
    out = dict(sample)
    for k in ("points", "image"):
        out[k] = np.array(sample[k], copy=True)
    xyz = out["points"][:, :3].astype(np.float64)
    K = out["K_image"].astype(np.float64)
    center = out["gt_center"].astype(np.float64)
    rot = out["gt_rotation"].astype(np.float64)
    axis = out["gt_axis"].astype(np.float64)
    size = out["gt_size"].astype(np.float64)
    calyx = out["gt_calyx"].astype(np.float64)
    image = out["image"]
    source = sample.get("source_rgb") is not None
    if source:
        Ks = out["K_source"].astype(np.float64)
        src_rgb, src_depth = out["source_rgb"], out["source_depth"]

    if ac.rotate_deg > 0:
        R = _rotation_z(np.radians(rng.uniform(-ac.rotate_deg, ac.rotate_deg)))
        xyz, center, axis, calyx = xyz @ R.T, center @ R.T, axis @ R.T, calyx @ R.T
        rot = geometry.rotation_from_axis(axis)  # the labels' roll (geometry.canonical_boxes)
        image = _warp_image(image, K @ R @ np.linalg.inv(K))
        if source:
            Hs = Ks @ R @ np.linalg.inv(Ks)
            src_rgb = _warp_image(src_rgb, Hs)
            src_depth = _warp_image(src_depth, Hs, cv2.INTER_NEAREST)
    if rng.uniform() < ac.flip_prob:
        xyz, center, axis, calyx = (v * MIRROR for v in (xyz, center, axis, calyx))
        rot = _mirrored_rotations(rot)
        image = image[:, ::-1].copy()
        K = _mirrored_K(K, image.shape[1])
        if source:
            src_rgb, src_depth = src_rgb[:, ::-1].copy(), src_depth[:, ::-1].copy()
            Ks = _mirrored_K(Ks, src_rgb.shape[1])
    scale = rng.uniform(ac.scale_min, ac.scale_max)
    xyz, center, size, calyx = xyz * scale, center * scale, size * scale, calyx * scale
    if ac.jitter_m > 0:
        xyz = xyz + rng.normal(0.0, ac.jitter_m, xyz.shape)
    gain = rng.uniform(1.0 - ac.brightness, 1.0 + ac.brightness)

    valid = out["point_valid"]
    out["points"][:, :3] = np.where(valid[:, None], xyz, 0.0)
    out["points"][:, 3:] = np.clip(out["points"][:, 3:] * gain, 0.0, 1.0)
    out["image"] = np.clip(image * gain, 0.0, 1.0).astype(np.float32)
    out["K_image"] = K.astype(np.float32)
    out["gt_center"], out["gt_rotation"] = center.astype(np.float32), rot.astype(np.float32)
    out["gt_axis"], out["gt_size"] = axis.astype(np.float32), size.astype(np.float32)
    out["gt_calyx"] = calyx.astype(np.float32)
    if source:
        out["source_rgb"] = np.clip(src_rgb * gain, 0, 255).astype(np.uint8)
        out["source_depth"] = (src_depth * scale).astype(np.float32)
        out["K_source"] = Ks.astype(np.float32)
    return out


def _mirrored_rotations(rot):
    """Box rotations [..., 3, 3] (numpy or jax, box axes as columns) of the scene mirrored
    x -> -x: S R is a reflection, so its third column is negated to stay right-handed with the
    mirrored fruit axis first."""
    return MIRROR[:, None] * rot * np.array([1.0, 1.0, -1.0], np.float32)


def _mirrored_K(K, width: int):
    """Intrinsics [..., 3, 3] (numpy or jax) of the image mirrored left-right: pixel u ->
    width - u for the point x -> -x in the camera frame (fx stays, skew and cx change)."""
    u_flip = np.array([[-1.0, 0.0, width], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    return u_flip @ K @ np.diag(MIRROR)


def mirror_batch(batch: Batch) -> Batch:
    """The batch mirrored left-right (jit-able): augment's flip without its randomness. Points
    and ground truth have x -> -x (box rotations S R with the third column negated), the image
    and the refiner's source RGB-D are mirrored and their intrinsics follow (`_mirrored_K`).
    Point order, and so `neighbors` and `interp`, is unchanged: location q of the mirrored
    batch is the mirror image of location q of the batch."""
    s = jnp.asarray(MIRROR)
    points = jnp.concatenate([batch.points[..., :3] * s, batch.points[..., 3:]], -1)
    out = dataclasses.replace(
        batch,
        points=points,
        image=batch.image[:, :, ::-1],
        K_image=_mirrored_K(batch.K_image, batch.image.shape[2]),
        gt_center=batch.gt_center * s,
        gt_rotation=_mirrored_rotations(batch.gt_rotation),
        gt_axis=batch.gt_axis * s,
        gt_calyx=batch.gt_calyx * s,
    )
    if batch.source_rgb is not None:
        out = dataclasses.replace(
            out,
            source_rgb=batch.source_rgb[:, :, ::-1],
            source_depth=batch.source_depth[:, :, ::-1],
            K_source=_mirrored_K(batch.K_source, batch.source_rgb.shape[2]),
        )
    return out


_augment_sample = augment  # `batches` takes a flag named `augment`.


def collate(samples: list[dict]) -> Batch:
    """Stacks sample dicts (keys = BATCH_FIELDS) into a numpy `Batch`."""
    return Batch(
        **{
            k: jax.tree.map(lambda *a: np.stack(a), *[s.get(k) for s in samples])
            for k in BATCH_FIELDS
        }
    )


_CACHE: dict = {}  # key -> (sample dict, bytes), oldest first


def _nbytes(sample: dict) -> int:
    return sum(np.asarray(x).nbytes for x in jax.tree.leaves(sample))


def _cached_sample(dataset, sample, config) -> dict:
    """`load_sample` memoised in memory by (dataset, sample id, data and grouping config), up to
    config.data.cache_mb megabytes for all datasets together (the oldest entries leave first;
    a sample holds 2.2 MB at the defaults, 1.6 of it the refiner's source canvas)."""
    key = (
        str(getattr(dataset, "path", id(dataset))),
        str(sample.id),
        json.dumps(
            [
                config.data.to_dict(),
                config.model.sa_centers,
                config.model.sa_neighbors,
                len(config.model.fp_channels),
                config.model.refine.enabled,
            ],
            sort_keys=True,
            default=str,
        ),
    )
    if key in _CACHE:
        return _CACHE[key][0]
    value = load_sample(dataset, sample, config)
    size = _nbytes(value)
    budget = config.data.cache_mb * 2**20
    used = sum(n for _, n in _CACHE.values())
    while _CACHE and used + size > budget:
        used -= _CACHE.pop(next(iter(_CACHE)))[1]
    if size <= budget:
        _CACHE[key] = (value, size)
    return value


def batches(
    dataset,
    split: str,
    config,
    seed: int,
    augment: bool,
    shuffle: bool,
    drop_remainder: bool,
) -> Iterator[Batch]:
    """One pass over `dataset.split(split)` in batches of config.data.batch_size (numpy).

    dataset: an `orchard.dataset.Dataset` or a path to read with `read_dataset`. seed drives the
    shuffle and the augmentation. Without drop_remainder the last, smaller batch is yielded too.
    """
    if isinstance(dataset, str | os.PathLike):  # (a str has a .split method of its own)
        from orchard.dataset import read_dataset

        dataset = read_dataset(dataset)
    samples = list(dataset.split(split))
    if not samples:
        raise ValueError(f"dataset {getattr(dataset, 'path', dataset)}: split {split!r} is empty")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(samples)) if shuffle else np.arange(len(samples))
    bs = config.data.batch_size
    stop = len(order) - len(order) % bs if drop_remainder else len(order)
    for start in range(0, stop, bs):
        chunk = [_cached_sample(dataset, samples[i], config) for i in order[start : start + bs]]
        if augment:
            chunk = [_augment_sample(s, rng, config) for s in chunk]
        yield collate(chunk)
