"""FreshNet in Flax: point branch, image branch, fusion and per-location heads.

The ideas of FRESHNet (Son et al., Agriculture 2024; TR3D + image fusion): a 3D branch over the
coloured point cloud, a 2D branch over the RGB image, image features sampled bilinearly at the
projections of 3D locations and concatenated (TR3D+FF), and per-location heads predicting
objectness, the box (centre offset, log size) and the fruit axis as a unit 3-vector (the box's
first axis points from the centre to the calyx; roll about it is not predicted).

Point branch: PointNet++-style set abstraction, three levels (k-NN grouping with a radius mask,
a shared layer, max pooling, an MLP per centre), then feature propagation (3-NN inverse
squared distance interpolation) back to the first level, whose centres are the detection
locations (TR3D's single assignment level), or with a third layer back to every sampled point
(`data.detection_level`; with `post.candidate_cell_m` so that many locations on one fruit
do not fill the candidates). Level-l centres are the first N_l points of the randomly ordered
cloud (random sampling as in RandLA-Net, not farthest-point sampling) and the neighbour indices come
with the batch (`data.neighborhoods`, exact k-NN by a k-d tree in the loader, cached with the
sample): on the 2-core CPU, in-graph FPS (1024 of 8192 points) took 0.9 s and brute-force k-NN
1.1 s per batch of 8, more than the whole training step now costs. A dense voxel 3D-conv
backbone is costlier still: one 3x3x3 32-channel layer over a 48x32x32 frustum grid took
2.6 CPU-seconds (forward + backward, batch of 8), against ~0.5 for this whole step. All shapes
are static. Normalisation is LayerNorm (points) and GroupNorm (image): no mutable state, so
`model.apply({'params': p}, batch, train=...)` is all training needs.

The image branch is a small CNN trained end to end; `save_image_branch` / `load_image_branch`
move its parameters in and out (pretrained weights, when someone has them).

Second stage (model.refine.enabled; not in FRESHNet): `PatchRefiner` crops a metric RGB-D patch
around each proposal from the full-resolution image (`crop_patches`; the batch's source_*
fields) and predicts the box and axis again from it, with a quality logit (the IoU of its box
with the fruit's) that rescores the candidates. Training proposals are label centres moved at
random (`losses.refine_proposals`) and the first stage's best candidates; at inference the
first stage's candidates are refined and rescored before NMS (`train.make_forward`,
`postprocess.with_refined`). With model.refine.calyx_keypoint it also finds the calyx in the
patch (`CalyxHeatmap`, a soft-argmax over the patch's surface points: `calyx_from_heatmap`) and
predicts whether it shows; the axis then points from the refined centre to that point, blended
with the regressed axis by the visibility.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from freshnet_jax import postprocess
from freshnet_jax.data import detection_level
from freshnet_jax.geometry import unit
from gsplat_jax.io import atomic


def default_model_config() -> ml_collections.ConfigDict:
    """Every FreshNet field: data, augment, model, loss, post (decoding and NMS)."""
    c = ml_collections.ConfigDict()
    c.data = dict(
        num_points=8192,
        min_depth_m=0.2,
        max_depth_m=5.0,
        image_size=(128, 192),  # (Hi, Wi) of the image branch input.
        source_size=(400, 600),  # (Hs, Ws) canvas of the full-resolution RGB-D the refiner crops.
        max_labels=48,
        max_occlusion=1.0,  # applied when reading; the training limit is a loss mask.
        batch_size=8,
        seed=0,
        cache_mb=4096.0,  # the loader keeps loaded samples up to this many MB in memory
    )
    c.augment = dict(
        rotate_deg=10.0,
        flip_prob=0.5,
        scale_min=0.9,
        scale_max=1.1,
        jitter_m=0.002,
        brightness=0.1,
    )
    c.model = dict(
        point_channels=32,  # per-point features (rgb + sampled image features) before SA1.
        sa_centers=(1024, 256, 64),  # level 1 centres are the detection locations.
        sa_neighbors=(16, 16, 16),
        sa_radius_m=(0.06, 0.2, 0.6),
        sa_channels=((32, 64), (64, 128), (128, 192)),
        # One feature propagation layer a level, from the coarsest down: (128, 96) ends at
        # level 1, whose centres are the detection locations; a third layer (e.g.
        # (128, 96, 96)) detects at every sampled point (`data.detection_level`).
        fp_channels=(128, 96),
        image_channels=(16, 32, 48, 48),
        image_strides=(2, 2, 1, 1),  # product = stride of the sampled feature map.
        image_groups=4,
        fusion="concat",  # 'concat' | 'add' (image features into the point features).
        head_channels=96,
        offset_scale_m=0.05,
        size_prior_m=0.075,
        prior_prob=0.01,
        # Second stage: an RGB-D patch of patch_m x patch_m metres around each proposal centre,
        # cropped from the data.source_size canvas at patch_px x patch_px, a CNN -> centre, size,
        # axis and a quality logit (`PatchRefiner`). Its boxes train on the max_proposals least
        # occluded labels of a sample, their true centres moved by N(0, proposal_noise_m) per
        # coordinate; its quality also on the train_candidates best first-stage candidates.
        refine=dict(
            enabled=True,
            patch_m=0.16,
            patch_px=48,  # 3.3 mm a sample; 32 px at stride 1 first: same quality, 1.33x the step
            channels=(32, 48, 64, 96),
            strides=(2, 2, 2, 2),
            groups=4,
            hidden=128,
            max_proposals=32,
            proposal_noise_m=0.01,
            train_candidates=16,
            # A calyx heatmap over the patch (`CalyxHeatmap`): where the calyx shows, the axis
            # points from the refined centre to the point it finds (`calyx_from_heatmap`).
            calyx_keypoint=True,
        ),
    )
    c.loss = dict(
        objectness_weight=1.0,
        box_weight=1.0,
        axis_weight=1.0,
        axis_loss="cos",  # 'cos': 1 - cos; 'abs_cos': 1 - |cos| (symmetric).
        focal_alpha=0.25,
        focal_gamma=2.0,
        assign_k=4,
        assign_radius_m=0.12,
        # Only locations inside the label's box (grown by the margin) are the fruit's positives,
        # the k nearest of all where none is (`losses.assign`).
        assign_inside_box=False,
        assign_box_margin_m=0.005,
        ignore_excluded=True,  # locations of fruits over the occlusion limit: no objectness.
        refine_box_weight=1.0,  # model.refine: DIoU and axis loss of the refined boxes.
        refine_axis_weight=1.0,
        refine_quality_weight=1.0,  # its quality logit: BCE against the refined box's IoU.
        # model.refine.calyx_keypoint: L1 of the found calyx point (in prior radii) where the
        # calyx shows, and BCE of its visibility logit.
        refine_calyx_weight=0.25,  # 1.0: calyx-visible angle as good, detection 0.04 worse
    )
    c.post = dict(
        score_threshold=0.3,
        nms_iou=0.2,
        pre_nms_topk=128,
        # Before the top-k, only the best location of each cell of this many metres of the
        # predicted centres stays a candidate (`postprocess.voxel_peaks`; 0: all of them).
        candidate_cell_m=0.0,
        max_detections=48,
        # model.refine: score = first-stage score^(1 - w) * sigmoid(refiner quality)^w.
        refine_score_weight=0.75,
        # Test-time flip: both stages also see the batch mirrored left-right and their
        # predictions are averaged (`train.make_forward`; twice the inference cost; test
        # neutral F1 +0.008 to +0.019 in six evaluations of three models, README).
        flip_test=True,
    )
    return c


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Outputs:
    """Per-location predictions for B samples and Q locations.

    locations: [B, Q, 3] camera frame; location_valid: [B, Q] bool; objectness: [B, Q] logits;
    center_offset: [B, Q, 3] metres (box centre = location + offset); log_size: [B, Q, 3] log
    full extents (metres) along the box axes; axis: [B, Q, 3] unit fruit axis. refined: the
    second stage's boxes at the proposals `FreshNet` was given (None without).
    """

    locations: jax.Array
    location_valid: jax.Array
    objectness: jax.Array
    center_offset: jax.Array
    log_size: jax.Array
    axis: jax.Array
    refined: Refined | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Refined:
    """The refiner's boxes at R proposals per sample. centers: [B, R, 3] camera frame;
    log_size: [B, R, 3] log full extents; axis: [B, R, 3] unit fruit axis; quality: [B, R]
    logit of the refined box's IoU with the fruit it stands on (0 off fruits). With
    model.refine.calyx_keypoint (None without): calyx [B, R, 3] the calyx point found in the
    patch, calyx_visible [B, R] the logit that the calyx shows (then `axis` leans on it)."""

    centers: jax.Array
    log_size: jax.Array
    axis: jax.Array
    quality: jax.Array
    calyx: jax.Array | None = None
    calyx_visible: jax.Array | None = None


def _gather(x, idx):
    """x: [B, P, ...], idx: [B, ...] -> x gathered per batch element."""
    return jax.vmap(lambda a, i: a[i])(x, idx)


def feature_grid(size: int, strides) -> tuple[int, float, float]:
    """Where the cells of 3x3 'SAME' convolutions (`Conv3x3`) with `strides` over `size` input
    pixels lie along one image axis -> (cells, origin, step): cell j is centred at origin +
    step j in the input's continuous pixel coordinates (pixel centres at +0.5). A stride-2 layer
    over an even length pads (0, 1), so its cell j sits on input cell 2 j + 1."""
    cells, origin, step = size, 0.5, 1.0
    for s in strides:
        cells, (low, _) = _same_padding(cells, s)
        origin += step * (1 - low)  # the window's centre: input cell s j - low + 1
        step *= s
    return cells, origin, step


def sample_image(fmap, uv, image_hw, strides=()):
    """Bilinear sampling. fmap: [h, w, C] features of `Conv3x3` layers with `strides` over an
    image of image_hw = (H, W) pixels (strides () : fmap is that image); uv: [N, 2] continuous
    pixel coordinates of the image (pixel centres at +0.5) -> ([N, C], inside [N] bool). Cell
    (i, j) is centred where its convolution windows are (`feature_grid`); clamped to the edge
    cells within the image, 0 outside it."""
    h, w, _ = fmap.shape
    (hc, oy, sy), (wc, ox, sx) = (feature_grid(int(n), strides) for n in image_hw)
    if (hc, wc) != (h, w):
        raise ValueError(f"a {h} x {w} feature map is no {tuple(strides)}-strided {image_hw} image")
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= image_hw[1]) & (uv[:, 1] >= 0)
    inside &= uv[:, 1] <= image_hw[0]
    fx = jnp.clip((uv[:, 0] - ox) / sx, 0.0, w - 1.0)
    fy = jnp.clip((uv[:, 1] - oy) / sy, 0.0, h - 1.0)
    x0 = jnp.clip(jnp.floor(fx).astype(jnp.int32), 0, w - 2 if w > 1 else 0)
    y0 = jnp.clip(jnp.floor(fy).astype(jnp.int32), 0, h - 2 if h > 1 else 0)
    x1, y1 = jnp.minimum(x0 + 1, w - 1), jnp.minimum(y0 + 1, h - 1)
    ax, ay = (fx - x0)[:, None], (fy - y0)[:, None]
    top = fmap[y0, x0] * (1 - ax) + fmap[y0, x1] * ax
    bottom = fmap[y1, x0] * (1 - ax) + fmap[y1, x1] * ax
    out = top * (1 - ay) + bottom * ay
    return jnp.where(inside[:, None], out, 0.0), inside


def project(xyz, K):
    """xyz: [N, 3] camera frame, K: [3, 3] -> uv [N, 2] (z clamped to >= 1e-3)."""
    p = xyz @ K.T
    return p[:, :2] / jnp.maximum(p[:, 2:3], 1e-3)


class MLP(nn.Module):
    """Dense -> LayerNorm -> ReLU per layer over the last axis."""

    channels: tuple

    @nn.compact
    def __call__(self, x):
        for c in self.channels:
            x = nn.relu(nn.LayerNorm()(nn.Dense(c)(x)))
        return x


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction over given neighbourhoods: a shared layer over
    [features_j, (p_j - c) / radius] for the k neighbours j of each centre c (neighbours beyond
    `radius` masked, the nearest always kept), max pooling, then an MLP per centre. The first
    layer is linear in both inputs, so it is evaluated per point and gathered."""

    radius: float
    channels: tuple

    @nn.compact
    def __call__(self, xyz, feats, valid, centers, center_valid, nbr):
        """xyz: [B, P, 3], feats: [B, P, C], valid: [B, P], centers: [B, N, 3], center_valid:
        [B, N], nbr: [B, N, k] -> features [B, N, channels[-1]] (0 at invalid centres)."""
        c0 = self.channels[0]
        position = nn.Dense(c0, use_bias=False)  # one kernel for points and centres.
        per_point = nn.Dense(c0)(feats) + position(xyz / self.radius)
        d2 = jnp.sum((_gather(xyz, nbr) - centers[:, :, None]) ** 2, -1)
        keep = ((d2 <= self.radius**2) & _gather(valid, nbr)).at[..., 0].set(True)
        # max_j relu(a_j - c) = relu(max_j a_j - c): pool before the centre term and the ReLU,
        # so that only the gather and the max touch the [B, N, k, C] tensor.
        pooled = jnp.max(jnp.where(keep[..., None], _gather(per_point, nbr), -jnp.inf), axis=2)
        h = nn.relu(pooled - position(centers / self.radius))
        h = MLP(tuple(self.channels[1:]))(nn.LayerNorm()(h))
        return jnp.where(center_valid[..., None], h, 0.0)


class FeaturePropagation(nn.Module):
    """Interpolates coarse features onto fine centres from their 3 nearest coarse centres
    (inverse squared distance), concatenates the fine features, applies an MLP."""

    channels: tuple

    @nn.compact
    def __call__(self, fine_xyz, fine_feats, coarse_xyz, coarse_feats, coarse_valid, idx):
        """fine_xyz: [B, N, 3], fine_feats: [B, N, C], coarse_*: [B, N', ...], idx: [B, N, 3]
        -> [B, N, channels[-1]]."""
        d2 = jnp.sum((_gather(coarse_xyz, idx) - fine_xyz[:, :, None]) ** 2, -1)
        w = jnp.where(_gather(coarse_valid, idx), 1.0 / (d2 + 1e-4), 0.0)
        w = w / jnp.maximum(jnp.sum(w, -1, keepdims=True), 1e-9)
        near = _gather(coarse_feats, idx)  # [B, N, 3, C]
        # A sum of three products, not jnp.sum over the axis: XLA's CPU backend turns that
        # reduction into a slow dot under the members' vmap.
        interp = sum(near[:, :, j] * w[:, :, j, None] for j in range(idx.shape[-1]))
        return MLP(self.channels)(jnp.concatenate([interp, fine_feats], axis=-1))


def _same_padding(n: int, stride: int, k: int = 3) -> tuple[int, tuple[int, int]]:
    """Output length and (low, high) padding of a 'SAME' convolution (XLA's rule)."""
    out = -(-n // stride)
    total = max((out - 1) * stride + k - n, 0)
    return out, (total // 2, total - total // 2)


class Conv3x3(nn.Module):
    """3x3 convolution, 'SAME' padding, as one matmul over the 9 shifted views (im2col).

    The parameters and the result are those of `nn.Conv(features, (3, 3), strides, 'SAME')`
    (kernel [3, 3, Cin, Cout], bias [Cout]). Why not nn.Conv: the sweep vmaps the training step
    over members, and XLA's CPU backend runs a member-batched conv as a grouped convolution
    whose kernel gradient is slow; the im2col matmul batches cleanly (the 6-member image branch
    step took 0.63 s as a grouped conv, 0.22 s this way; one member 0.030 s against 0.054 s)."""

    features: int
    stride: int

    @nn.compact
    def __call__(self, x):
        """x: [..., H, W, Cin] -> [..., ceil(H / stride), ceil(W / stride), features]."""
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        s = self.stride
        ho, pad_h = _same_padding(x.shape[-3], s)
        wo, pad_w = _same_padding(x.shape[-2], s)
        xp = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [pad_h, pad_w, (0, 0)])
        views = [
            xp[..., i : i + (ho - 1) * s + 1 : s, j : j + (wo - 1) * s + 1 : s, :]
            for i in range(3)
            for j in range(3)
        ]
        patches = jnp.concatenate(views, axis=-1)  # [..., ho, wo, 9 Cin], (i, j, c) order.
        return patches @ kernel.reshape(9 * cin, self.features) + bias


class ImageBranch(nn.Module):
    """Small CNN: 3x3 conv -> GroupNorm -> ReLU per layer. [B, Hi, Wi, 3] -> [B, h, w, C] at
    stride prod(strides). Parameter names and shapes are those of nn.Conv layers (Conv_0, ...),
    so pretrained weights of that structure load unchanged."""

    channels: tuple
    strides: tuple
    groups: int

    @nn.compact
    def __call__(self, image):
        x = image - 0.5
        for i, (c, s) in enumerate(zip(self.channels, self.strides, strict=True)):
            x = Conv3x3(c, s, name=f"Conv_{i}")(x)
            x = nn.relu(nn.GroupNorm(num_groups=self.groups)(x))
        return x


class BoxHead(nn.Module):
    """Box and axis from features: centre offset (zero at init, in units of offset_scale_m),
    log full size (log size_prior_m at init) and the unit fruit axis. h: [..., C] ->
    (offset [..., 3] metres, log_size [..., 3], axis [..., 3])."""

    offset_scale_m: float
    size_prior_m: float

    @nn.compact
    def __call__(self, h):
        offset = nn.Dense(3, kernel_init=nn.initializers.zeros)(h) * self.offset_scale_m
        log_size = nn.Dense(
            3,
            kernel_init=nn.initializers.zeros,
            bias_init=nn.initializers.constant(np.log(self.size_prior_m)),
        )(h)
        axis = unit(nn.Dense(3)(h))
        return offset, log_size, axis


def crop_patches(rgb, depth, K, centers, patch_m: float, patch_px: int):
    """RGB-D patches around 3D centres, for one sample.

    rgb: [Hs, Ws, 3] uint8 (or float in [0, 255]); depth: [Hs, Ws] metres (0 = none); K: [3, 3]
    of that image; centers: [R, 3] camera frame. -> [R, P, P, 7] with P = patch_px: a square of
    patch_m x patch_m metres facing the camera at each centre, sampled on a P x P grid of
    pixel positions (bilinear colour, nearest depth): colour - 0.5, the back-projected point
    minus the centre in units of patch_m / 2 (clipped to +-2), and depth validity; zeros where
    the grid leaves the image or has no depth (colour zero only outside the image).
    """
    r, p = centers.shape[0], patch_px
    h, w = depth.shape
    z = jnp.maximum(centers[:, 2], 0.05)
    uv = project(centers, K)
    g = (jnp.arange(p) + 0.5) / p * 2.0 - 1.0
    u = uv[:, 0, None, None] + g[None, None, :] * (0.5 * patch_m * K[0, 0] / z)[:, None, None]
    v = uv[:, 1, None, None] + g[None, :, None] * (0.5 * patch_m * K[1, 1] / z)[:, None, None]
    q = jnp.stack(jnp.broadcast_arrays(u, v), axis=-1).reshape(-1, 2)  # [R P P, 2]
    colour, inside = sample_image(rgb.astype(jnp.float32) / 255.0, q, (h, w))
    iu = jnp.clip(jnp.floor(q[:, 0]).astype(jnp.int32), 0, w - 1)
    iv = jnp.clip(jnp.floor(q[:, 1]).astype(jnp.int32), 0, h - 1)
    inside &= (q[:, 0] < w) & (q[:, 1] < h)
    d = jnp.where(inside, depth[iv, iu], 0.0)
    valid = d > 0
    y = (q[:, 1] - K[1, 2]) / K[1, 1]
    x = (q[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    xyz = jnp.stack([x * d, y * d, d], axis=-1).reshape(r, p, p, 3)
    rel = jnp.clip((xyz - centers[:, None, None]) / (0.5 * patch_m), -2.0, 2.0)
    valid = valid.reshape(r, p, p, 1)
    colour = jnp.where(inside[:, None], colour - 0.5, 0.0).reshape(r, p, p, 3)
    return jnp.concatenate([colour, jnp.where(valid, rel, 0.0), valid.astype(jnp.float32)], -1)


class PatchRefiner(nn.Module):
    """Second stage: a CNN over the RGB-D patch at each proposal (`crop_patches`) -> its box.

    The patch is image-aligned, so the unit ray to the proposal joins the flattened CNN
    features before the heads (the camera-frame axis of a fruit seen off-centre differs from
    one seen in the middle by the ray's angle). config: model.refine; size_prior_m: the log
    size head's initial value."""

    config: ml_collections.ConfigDict
    size_prior_m: float

    @nn.compact
    def __call__(self, source_rgb, source_depth, K_source, centers) -> Refined:
        """source_rgb: [B, Hs, Ws, 3]; source_depth: [B, Hs, Ws]; K_source: [B, 3, 3];
        centers: [B, R, 3] proposals (no gradient flows into them) -> Refined [B, R, ...]."""
        rc = self.config
        centers = jax.lax.stop_gradient(centers)
        b, r = centers.shape[:2]
        patches = jax.vmap(lambda *a: crop_patches(*a, rc.patch_m, rc.patch_px))(
            source_rgb, source_depth, K_source, centers
        )
        flat = patches.reshape((b * r,) + patches.shape[2:])
        x, maps = flat, []
        for i, (c, s) in enumerate(zip(rc.channels, rc.strides, strict=True)):
            x = Conv3x3(c, s, name=f"Conv_{i}")(x)
            x = nn.relu(nn.GroupNorm(num_groups=rc.groups)(x))
            maps.append(x)
        ray = unit(centers)
        h = jnp.concatenate([x.reshape(b, r, -1), ray], axis=-1)
        h = MLP((rc.hidden, rc.hidden))(h)
        offset, log_size, axis = BoxHead(rc.patch_m / 4, self.size_prior_m)(h)
        quality = nn.Dense(1, name="quality")(h)[..., 0]
        out = Refined(centers=centers + offset, log_size=log_size, axis=axis, quality=quality)
        if not rc.calyx_keypoint:
            return out
        if len(maps) < 2:
            raise ValueError(
                f"model.refine.calyx_keypoint needs two or more refiner layers, got channels "
                f"{tuple(rc.channels)}"
            )
        logits = CalyxHeatmap(16, rc.groups, name="calyx_heatmap")(
            maps[0], maps[1], h.reshape(b * r, -1)
        )
        rel = calyx_from_heatmap(logits, flat)
        calyx = centers + rel.reshape(b, r, 3) * (0.5 * rc.patch_m)
        visible = nn.Dense(1, name="calyx_visible")(h)[..., 0]
        # The axis towards the found calyx where it shows (no gradient into the centre: the box
        # losses alone move it), the regressed one where it does not, blended by visibility.
        to_calyx = unit(calyx - jax.lax.stop_gradient(out.centers))
        p = jax.nn.sigmoid(visible)[..., None]
        blend = unit(p * to_calyx + (1.0 - p) * axis)
        return dataclasses.replace(out, axis=blend, calyx=calyx, calyx_visible=visible)


class CalyxHeatmap(nn.Module):
    """Calyx heatmap logits of the refiner's patches at its first feature map's resolution: the
    second map plus the patch's global features through a 3x3 convolution, upsampled to the
    first map and joined with it, then 1x1 layers (a small U-Net step; with 3x3 convolutions at
    both levels, 48 and 32 channels wide, the training step took 1.35x the keypoint-free one,
    against 1.13-1.17x now).

    fine: [N, h, w, C0], coarse: [N, h', w', C1] (h = s h' or less: 'SAME' strides), h:
    [N, D] -> [N, h, w] logits. channels: the width of its layers."""

    channels: int
    groups: int

    @nn.compact
    def __call__(self, fine, coarse, h):
        c = self.channels
        y = nn.Dense(c)(coarse) + nn.Dense(c)(h)[:, None, None, :]
        y = nn.relu(nn.GroupNorm(num_groups=self.groups)(Conv3x3(c, 1)(nn.relu(y))))
        y = nn.Dense(c)(y)
        sh, sw = -(-fine.shape[1] // coarse.shape[1]), -(-fine.shape[2] // coarse.shape[2])
        y = jnp.repeat(jnp.repeat(y, sh, axis=1), sw, axis=2)[:, : fine.shape[1], : fine.shape[2]]
        y = nn.relu(nn.GroupNorm(num_groups=self.groups)(y + nn.Dense(c)(fine)))
        # No bias: the logits only meet a softmax over the cells (`calyx_from_heatmap`), so a
        # bias would get a gradient of exactly zero, and Adam would turn its float noise into
        # steps of up to the learning rate.
        return nn.Dense(1, use_bias=False)(y)[..., 0]


def calyx_from_heatmap(logits, patches):
    """Soft-argmax of calyx heatmaps over the patches' surface points (integral regression).

    logits: [N, h, w] over cells of f x f patch samples (f = P / h); patches: [N, P, P, 7]
    (`crop_patches`) -> [N, 3]: the softmax-weighted mean of the cells' mean back-projected
    point (relative to the patch centre, in units of patch_m / 2), over cells with depth; a
    convex combination of observed surface points (zeros for a patch with no depth at all)."""
    n, hc, wc = logits.shape
    p = patches.shape[1]
    if p % hc or p % wc or p // hc != p // wc:
        raise ValueError(f"a {p} x {p} patch does not split into {hc} x {wc} heatmap cells")
    f = p // hc
    valid = patches[..., 6].reshape(n, hc, f, wc, f)
    rel = patches[..., 3:6].reshape(n, hc, f, wc, f, 3)
    count = jnp.sum(valid, axis=(2, 4))
    cell = jnp.sum(rel * valid[..., None], axis=(2, 4)) / jnp.maximum(count, 1.0)[..., None]
    w = jax.nn.softmax(jnp.where(count > 0, logits, -1e9).reshape(n, -1), axis=-1)
    w = jnp.where(jnp.any(count > 0, axis=(1, 2))[:, None], w, 0.0)
    return jnp.einsum("nk,nkc->nc", w, cell.reshape(n, -1, 3))


def refine(config, params, batch, centers) -> Refined:
    """The refiner of a FreshNet's `params` (its 'params' collection) at `centers` [B, R, 3]
    of `batch` (a `data.Batch` with its source_* fields): what `FreshNet(config)(batch,
    proposals=centers).refined` computes, without the first stage."""
    mc = config.model
    return PatchRefiner(mc.refine, mc.size_prior_m).apply(
        {"params": params["refiner"]},
        batch.source_rgb,
        batch.source_depth,
        batch.K_source,
        centers,
    )


class FreshNet(nn.Module):
    """FreshNet. `config` is `default_model_config()` (or a config embedding it); fields under
    config.model. __call__(batch: data.Batch, train: bool, proposals [B, R, 3] or None) ->
    Outputs with Q = the detection level's size (sa_centers[0], or data.num_points with a
    feature propagation layer per level), and `refined` at the proposals when
    model.refine.enabled (initialising, the first max_proposals label centres stand in for
    them). Training, the refiner also sees the first stage's N = refine.train_candidates
    highest-scoring candidate centres (the best of their post.candidate_cell_m cells; no
    gradient), appended: `refined` is then [B, R + N]."""

    config: ml_collections.ConfigDict

    @nn.compact
    def __call__(self, batch, train: bool = False, proposals=None) -> Outputs:
        mc = self.config.model  # no dropout or batch statistics: `train` adds candidates only.
        xyz, rgb = batch.points[..., :3], batch.points[..., 3:]
        valid = batch.point_valid.astype(bool)
        strides = tuple(mc.image_strides)
        fmap = ImageBranch(
            tuple(mc.image_channels),
            strides,
            mc.image_groups,
            name="image_branch",
        )(batch.image)

        def sample_at(points):
            uv = jax.vmap(project)(points, batch.K_image)
            hw = batch.image.shape[-3:-1]
            return jax.vmap(lambda f, q: sample_image(f, q, hw, strides)[0])(fmap, uv)

        # Early fusion (TR3D+FF): image features at each point's projection.
        img = sample_at(xyz)
        if mc.fusion == "concat":
            feats = nn.Dense(mc.point_channels)(jnp.concatenate([rgb, img], axis=-1))
        elif mc.fusion == "add":
            feats = nn.Dense(mc.point_channels)(rgb) + nn.Dense(mc.point_channels)(img)
        else:
            raise ValueError(f"model.fusion must be 'concat' or 'add', got {mc.fusion!r}")
        feats = nn.relu(nn.LayerNorm()(feats))

        levels = [(xyz, feats, valid)]
        for n, r, ch, nbr in zip(
            mc.sa_centers, mc.sa_radius_m, mc.sa_channels, batch.neighbors, strict=True
        ):
            p_xyz, p_feats, p_valid = levels[-1]
            c_xyz, c_valid = xyz[:, :n], valid[:, :n]
            c_feats = SetAbstraction(r, tuple(ch))(p_xyz, p_feats, p_valid, c_xyz, c_valid, nbr)
            levels.append((c_xyz, c_feats, c_valid))
        up_xyz, up_feats, up_valid = levels[-1]
        finer = levels[detection_level(self.config) : -1][::-1]  # level L-1 down to D
        for (f_xyz, f_feats, f_valid), ch, idx in zip(
            finer, mc.fp_channels, batch.interp[::-1], strict=True
        ):
            up_feats = FeaturePropagation((ch,))(f_xyz, f_feats, up_xyz, up_feats, up_valid, idx)
            up_xyz, up_valid = f_xyz, f_valid

        # Late fusion at the detection locations, then the heads.
        h = jnp.concatenate([up_feats, sample_at(up_xyz)], axis=-1)
        h = MLP((mc.head_channels, mc.head_channels))(h)
        prior = -np.log((1.0 - mc.prior_prob) / mc.prior_prob)
        objectness = nn.Dense(1, bias_init=nn.initializers.constant(prior))(h)[..., 0]
        offset, log_size, axis = BoxHead(mc.offset_scale_m, mc.size_prior_m)(h)
        refined = None
        if mc.refine.enabled:
            if proposals is None and self.is_initializing():
                proposals = batch.gt_center[:, : mc.refine.max_proposals]
            if proposals is not None and train and mc.refine.train_candidates > 0:
                centers = jax.lax.stop_gradient(up_xyz + offset)
                peak = postprocess.voxel_peaks(
                    centers, objectness, up_valid, self.config.post.candidate_cell_m
                )
                score = jnp.where(peak, objectness, -jnp.inf)
                _, top = jax.lax.top_k(jax.lax.stop_gradient(score), mc.refine.train_candidates)
                proposals = jnp.concatenate([proposals, _gather(centers, top)], axis=1)
            if proposals is not None:
                refined = PatchRefiner(mc.refine, mc.size_prior_m, name="refiner")(
                    batch.source_rgb, batch.source_depth, batch.K_source, proposals
                )
        return Outputs(
            locations=up_xyz,
            location_valid=up_valid,
            objectness=objectness,
            center_offset=offset,
            log_size=log_size,
            axis=axis,
            refined=refined,
        )


def save_image_branch(params, path) -> None:
    """Writes params['image_branch'] (msgpack, atomically) for later `load_image_branch`."""
    data = flax.serialization.msgpack_serialize(
        jax.tree_util.tree_map(np.asarray, flax.core.unfreeze(params["image_branch"]))
    )
    atomic.write_bytes(path, data)


def load_image_branch(params, path):
    """params (the 'params' collection) with its 'image_branch' replaced by the weights in
    `path` (written by `save_image_branch`, or converted from any pretrained CNN of the same
    structure). Raises FileNotFoundError when there is no such file, and ValueError naming
    `path` when the model has no image branch, the file is not such weights, or the structure
    or a shape differs."""
    if "image_branch" not in params:
        raise ValueError(f"{path}: the model has no image branch to load these weights into")
    with open(path, "rb") as f:
        data = f.read()
    try:
        loaded = flax.serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several types on a file that is not its format
        raise ValueError(f"{path}: not an image branch weights file (msgpack): {e}") from e
    if not isinstance(loaded, dict):
        raise ValueError(f"{path}: not an image branch weights file (no parameter tree)")
    current = flax.core.unfreeze(params["image_branch"])
    if jax.tree_util.tree_structure(loaded) != jax.tree_util.tree_structure(current):
        raise ValueError(f"{path}: image branch parameter tree differs from the model's")
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(current), strict=True):
        if not isinstance(a, np.ndarray) or a.shape != b.shape:
            raise ValueError(f"{path}: image branch shape {np.shape(a)} != model's {b.shape}")
    out = dict(flax.core.unfreeze(params))
    out["image_branch"] = jax.tree_util.tree_map(jnp.asarray, loaded)
    return out
