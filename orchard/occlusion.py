"""Occlusion rate of a fruit in an image (paper section 2.1.3, "Automated transfer to image
space"), two methods, and their report against a known truth.

Both methods compare a depth image of the fruit alone with the depth of the full splat,
rendered once per image (`scene_depth`; with `depth_mode` the expected depth 'ED', the
median depth 'MD', or the surface depth 'SD' of `gsplat_jax.rasterize`, where the ray enters
the Gaussian at which the transmittance falls to 0.5): a fruit pixel is occluded where the fruit
lies more than `depth_tolerance_m` (15 mm in the paper) behind the full splat. o = s_O / s_T
with s_T the fruit pixels inside the image and s_O the occluded ones.

  'paper'  The fruit's point cloud alone is z-buffered: every point fills the pixels of a disc
           of `point_radius_px` around its pixel (0: its own pixel only). Holes in the front of
           the cloud let points of the back show through; the splat is 5-8 cm nearer there, so
           fully visible fruits read as partly occluded (~13-16% in the paper).
  'ours'   The fruit's silhouette from a closed surface, no holes; `silhouette` picks it:
           'ellipsoid' (default): the ellipsoid inscribed in the fruit's 3D box (the label's
           box: semi-axes size / 2 along its axes), ray-cast exactly through the pixel
           centres; its depth is where each ray enters it. 'gaussians': the fruit's own
           Gaussians (those its cloud was sampled from, or for imported clouds those centred
           within `neighbour_radius_m` of its points; of those, the ones centred within
           `own_radius_factor` x its radius of its centre) rendered alone with the splatter
           into a crop around the fruit, alpha > `alpha_threshold`.
           `visibility='depth'` (default): the paper's 15 mm test against the full splat.
           `visibility='share'` ('gaussians' only): occluded where the fruit's Gaussians carry
           less than `min_share` of the weight in the full render than alone (w_full /
           alpha_alone < 0.5: more than half of the pixel shows something in front); the full
           render then carries each Gaussian's fruit as two extra channels (weight, weight x
           index) in its single pass (`scene_depth(..., owner)`). The depth test counts a
           faint edge in front (alpha > tol / gap) as occluding already; 'share' does not, but
           needs the splat itself as the full render.

On the default orchard's splat (10 held-out photos, 522 labels, benchmarks/labels.py) the
ellipsoid reads as well as the truth's own silhouette would: with the exact fruit mesh's
silhouette and depth in the same test against the splat's surface depth, mae 5.97 points and
3.3% on unoccluded fruits; 'ellipsoid' 6.06 / 3.3%; 'gaussians' 7.07 / 7.2% (its silhouettes
overlap the true ones with a median IoU of 0.72, 8.6 mm behind the true surface). What is left
is the splat's depth of what lies in front of the fruits; where the labelled photo is given,
`colour_refine` (on by default) moves the depth test's edges to the photo's (on the splat
made again on 2026-12-22, its 10 photos: 5.83 -> 4.75 points; orchard/colour_refine.py).

Measured against the synthetic orchard's truth (default config, 600 x 400 photos, fruits of
~150 px, every 8th photo: 541 labels, 37 with true occlusion <= 2%; clouds of ~2000 points per
fruit drawn from a mesh splat's fruit Gaussians), with the exact depth and instance images as
the full render: 'ours' with its Gaussians (depth test; before surface depths) mae 2.4
points, bias -0.6, mean on unoccluded fruits 1.1%;
'paper' with 1 px discs 2.8 / -0.8 / 1.1%, with single-pixel points 1.9 / +0.2 / 4.4% (holes).
With the mesh splat (orchard/mesh_splat.py defaults) as the full render, every method reads
~14 points too high (mae 14-15, unoccluded fruits at ~8%: its blurred leaves hide more of the
fruits than the meshes do): the splat's fidelity, not the test, dominates there.

A fruit's result is a `Silhouette` (a crop: corner, mask, depth); `rates` turns silhouettes into
occlusion rates, pixel counts and 2D boxes. `occlusion_report` and `write_scatter` measure a
method against the truth (e.g. the synthetic orchard's visibility.jsonl).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from gsplat_jax import binning, rendering, sh
from gsplat_jax.camera import Camera, camera_center, crop_intrinsics
from gsplat_jax.gaussians import Gaussians
from gsplat_jax.io import atomic
from orchard import colour_refine

METHODS = ("paper", "ours")
SILHOUETTES = ("ellipsoid", "gaussians")  # of 'ours'


def default_config() -> ml_collections.ConfigDict:
    """Occlusion settings (shared by `orchard.labels`)."""
    c = ml_collections.ConfigDict()
    c.method = "ours"
    c.depth_tolerance_m = 0.015  # the paper's 15 mm
    c.point_radius_px = 1.0  # 'paper': disc radius of a point in the z-buffer
    c.silhouette = "ellipsoid"  # 'ours': 'ellipsoid' (in the fruit's box) or 'gaussians'
    c.alpha_threshold = 0.5  # 'ours', 'gaussians': silhouette of the fruit-alone render
    # 'ours': 'depth' (15 mm test) or 'share' (weight in the full render; 'gaussians' only)
    c.visibility = "depth"
    # 'ours', 'share': visible where w_full >= min_share * alpha_alone. The full render carries
    # the owners' weight-mean index only, so a pixel where Gaussians of two fruits blend
    # matches neither and reads occluded for both (a known bias of this variant).
    c.min_share = 0.5
    c.neighbour_radius_m = 0.003  # 'ours', clouds without gaussian_ids
    # 'ours': of those Gaussians, a fruit's own are centred within this factor of its radius
    # (median distance of its points from its centre) of its centre (orchard.labels).
    c.own_radius_factor = 1.25  # > 1: a well-fitted splat has its Gaussians on the surface
    c.scene_min_alpha = 0.05  # full splat: pixels below this alpha have no depth (inf)
    c.crop_margin_px = 2  # 'ours': added around the Gaussians' 2-sigma extent
    c.max_margin_px = 48  # 'ours': cap of that extent (guards against huge Gaussians)
    c.near_m = 0.01
    # Depth of the depth test (the full splat's; the fruit's too with 'gaussians'): 'SD'
    # surface depth, 'MD' median depth (none where the alpha stays below 0.5) or 'ED'
    # expected depth. On all 4,708 photo labels of the default orchard's build, 'ours'
    # (ellipsoid) reads mae 6.4 points, 4.1% on unoccluded fruits with SD; on 10 photos
    # (benchmarks/labels, 522 labels) SD 6.1 / 3.3%, MD 7.1 / 3.5%, ED 12.8 / 1.8% (ED
    # underestimates: bias -8.3).
    c.depth_mode = "SD"
    # 'ours': the image's colours move the depth test's occluder edges (orchard.colour_refine)
    # where the labelled image is given (photos and their patches; an orbit view is the
    # splat's own render, whose colour edges are its depth edges).
    c.colour_refine = True
    c.colour_bins = 8  # cells per RGB channel of the image's colour model
    c.colour_band_px = 2.0  # pixels this close to the depth test's visible/occluded edge move
    c.colour_min_llr = 1.0  # the log-likelihood ratio a pixel needs to change side
    c.colour_rim_px = 1.0  # pixels this close to the silhouette's outline never turn occluded
    c.colour_min_samples = 50  # confident pixels of each kind an image needs
    return c


DEPTH_MODES = ("ED", "MD", "SD")


def check_depth_mode(mode: str, name: str) -> str:
    """`mode` if it is one of DEPTH_MODES, else ValueError naming the setting `name`."""
    if mode not in DEPTH_MODES:
        raise ValueError(f"{name} must be one of {DEPTH_MODES}, got {mode!r}")
    return mode


def _depth_mode(config) -> str:
    return check_depth_mode(config.depth_mode, "labels.depth_mode")


@dataclasses.dataclass
class SceneDepth:
    """The full splat seen from one camera: depth [H, W] its `depth_mode` depth (metres; inf
    where the splat's alpha is under `scene_min_alpha` or it has no median depth), alpha
    [H, W]; with fruit owners given, also fruit_weight [H, W] (the summed blending weight of
    all fruits' Gaussians) and fruit_index [H, W] (their weighted mean of fruit index + 1; 0
    where no fruit contributes); when asked for, rgb [H, W, 3] the splat's colours on a black
    background (not clipped); when given, image [H, W, 3] the labelled image itself (uint8
    RGB or float in [0, 1]; `colour_refine`)."""

    depth: np.ndarray
    alpha: np.ndarray
    fruit_weight: np.ndarray | None = None
    fruit_index: np.ndarray | None = None
    rgb: np.ndarray | None = None
    image: np.ndarray | None = None


@dataclasses.dataclass
class Silhouette:
    """One fruit alone in one image, a crop of it at pixel corner (x0, y0): mask [h, w] bool
    (fruit pixels, all inside the image), depth [h, w] fruit depth (inf off the mask), alpha
    [h, w] of the alone-render ('ours'; None for points)."""

    x0: int
    y0: int
    mask: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray | None = None


@dataclasses.dataclass
class FruitGaussians:
    """A fruit's own Gaussians, activated, padded with transparent slots to a bucketed count
    (few compiled shapes): means [G, 3], quats [G, 4] wxyz, scales [G, 3], opacities [G]."""

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray


def scene_depth(
    gaussians: Gaussians, camera: Camera, config, owner=None, rgb=False, image=None
) -> SceneDepth:
    """The full splat's render for the occlusion tests, once per image, shared by its fruits.

    One pass renders every channel asked for: the depth, the fruits' weight channels when
    `owner` is given, and the colours when `rgb` is set (a novel view's image and its labels'
    depth from the same render).

    Args:
      gaussians: the full splat [N].
      camera: the image's camera.
      owner: optional [N] int, the index of the fruit each Gaussian belongs to (-1: none),
        e.g. `orchard.labels.Fruits.owner`; needed by 'ours' with visibility 'share'.
      rgb: also render the splat's colours (its SH seen from the camera) into `SceneDepth.rgb`.
      image: optional [H, W, 3] the photo (or patch) being labelled, kept as
        `SceneDepth.image` for the 'ours' method's `colour_refine`.
    """
    mode = _depth_mode(config)
    if image is not None and np.shape(image) != (camera.height, camera.width, 3):
        raise ValueError(
            f"scene_depth: image {np.shape(image)} does not match the camera "
            f"({camera.height}, {camera.width}, 3)"
        )
    feats = []
    if rgb:
        centre = camera_center(jnp.asarray(camera.cam_from_world, jnp.float32), xnp=jnp)
        feats.append(sh.eval_sh(gaussians.sh_degree, gaussians.sh, gaussians.means - centre))
    n_rgb = 3 if rgb else 0
    if owner is not None:
        owner = np.asarray(owner)
        if owner.shape != (gaussians.capacity,):
            raise ValueError(f"owner must be [{gaussians.capacity}], got {owner.shape}")
        ind = (owner >= 0).astype(np.float32)
        feats.append(jnp.asarray(np.stack([ind, ind * (owner + 1)], -1), jnp.float32))
    if feats:
        out, alpha, _ = rendering.rasterization(
            gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities,
            jnp.concatenate(feats, axis=1), jnp.asarray(camera.cam_from_world, jnp.float32),
            jnp.asarray(camera.K, jnp.float32), width=camera.width, height=camera.height,
            render_mode="RGB+" + mode, tile_size=rendering.fastest_tile_size(),
        )  # fmt: skip
    else:
        out, alpha, _ = rendering.render(gaussians, camera, render_mode=mode)
    out = np.asarray(out)
    depth = out[..., -1]
    weight = index = None
    if owner is not None:
        weight = out[..., n_rgb]
        index = np.where(weight > 1e-6, out[..., n_rgb + 1] / np.maximum(weight, 1e-6), 0.0)
    depth, alpha = np.asarray(depth, np.float32), np.asarray(alpha[..., 0], np.float32)
    depth = np.where((alpha >= config.scene_min_alpha) & (depth > 0), depth, np.inf)
    return SceneDepth(
        depth, alpha, weight, None if index is None else index.astype(np.float32),
        out[..., :3] if rgb else None, image,
    )  # fmt: skip


def padded_count(n: int) -> int:
    """Slots for n Gaussians: n rounded up to 8 steps an octave, at least 64."""
    return _round_up(n, steps_per_octave=8, minimum=64)


def fruit_gaussians(gaussians: Gaussians, ids: np.ndarray, capacity=None) -> FruitGaussians:
    """The Gaussians `ids` [G] of a splat (dead ones dropped), padded to `capacity` slots
    (default: G rounded up to 8 steps an octave). Give all fruits of a scene one capacity and
    the fruit-alone renders compile once per crop size."""
    ids = np.unique(np.asarray(ids, np.int64))
    if len(ids) and (ids.min() < 0 or ids.max() >= gaussians.capacity):
        raise ValueError(f"gaussian ids out of range [0, {gaussians.capacity}): {ids.max()}")
    ids = ids[np.asarray(gaussians.alive)[ids]]
    n = len(ids)
    cap = padded_count(n) if capacity is None else int(capacity)
    if cap < n:
        raise ValueError(f"capacity {cap} is smaller than the fruit's {n} Gaussians")

    def take(a, fill):
        a = np.asarray(a, np.float32)[ids]
        pad = np.broadcast_to(np.asarray(fill, np.float32), (cap - n,) + a.shape[1:])
        return np.concatenate([a, pad])

    return FruitGaussians(
        means=take(gaussians.means, 0.0),
        quats=take(gaussians.quats, [1.0, 0.0, 0.0, 0.0]),
        scales=take(gaussians.scales, 1e-4),
        opacities=take(gaussians.opacities, 0.0),
    )


def neighbour_ids(tree, points: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the Gaussian centres within `radius` of any of points [P, 3]; `tree` is a
    scipy cKDTree of the splat's means [N, 3], built once and shared by all fruits."""
    hits = tree.query_ball_point(np.asarray(points), r=radius)
    return np.unique(np.concatenate([np.asarray(h, np.int64) for h in hits] + [np.zeros(0, int)]))


# --------------------------------------------------------------------------- 'paper' method


def _disc(radius: float) -> np.ndarray:
    r = int(np.floor(radius))
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dx**2 + dy**2 <= radius**2
    return np.stack([dx[keep], dy[keep]], -1)


def point_silhouettes(points_cam: list, K, width: int, height: int, config) -> list:
    """The 'paper' method: z-buffer of each fruit's points alone, all fruits at once.

    Args:
      points_cam: F arrays [P_f, 3], camera-frame points of each fruit.
      K: [3, 3]; width, height: the image.

    Returns:
      F `Silhouette`s (None where no point lands in the image).
    """
    K = np.asarray(K, np.float64)
    disc = _disc(float(config.point_radius_px))
    fruit, px, py, z = [], [], [], []
    for f, pts in enumerate(points_cam):
        pts = np.asarray(pts, np.float64)
        pts = pts[pts[:, 2] > config.near_m]
        u = np.floor(K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2]).astype(np.int64)
        v = np.floor(K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]).astype(np.int64)
        fruit.append(np.full(len(pts), f))
        px.append(u)
        py.append(v)
        z.append(pts[:, 2])
    fruit, px, py, z = (np.concatenate(a) if a else np.zeros(0) for a in (fruit, px, py, z))
    # Every point covers the disc around its pixel; keep the pixels inside the image.
    fruit = np.repeat(fruit.astype(np.int64), len(disc))
    px = (px[:, None] + disc[None, :, 0]).ravel()
    py = (py[:, None] + disc[None, :, 1]).ravel()
    z = np.repeat(z, len(disc))
    inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
    fruit, px, py, z = fruit[inside], px[inside], py[inside], z[inside]
    out = [None] * len(points_cam)
    if not len(fruit):
        return out
    nf = len(points_cam)
    x0 = np.full(nf, width)
    y0 = np.full(nf, height)
    x1 = np.zeros(nf, np.int64)
    y1 = np.zeros(nf, np.int64)
    np.minimum.at(x0, fruit, px)
    np.minimum.at(y0, fruit, py)
    np.maximum.at(x1, fruit, px + 1)
    np.maximum.at(y1, fruit, py + 1)
    w, h = np.maximum(x1 - x0, 0), np.maximum(y1 - y0, 0)
    base = np.concatenate([[0], np.cumsum(w * h)])
    buf = np.full(base[-1], np.inf)
    np.minimum.at(buf, base[fruit] + (py - y0[fruit]) * w[fruit] + (px - x0[fruit]), z)
    for f in np.unique(fruit):
        d = buf[base[f] : base[f + 1]].reshape(h[f], w[f]).astype(np.float32)
        out[f] = Silhouette(int(x0[f]), int(y0[f]), np.isfinite(d), d)
    return out


# --------------------------------------------------------------------------- 'ours' method


def _round_up(n: int, steps_per_octave: int, minimum: int) -> int:
    """Smallest value >= n on a grid of `steps_per_octave` (a power of 2) values per octave,
    at least `minimum` (few distinct compiled shapes)."""
    n = max(int(n), minimum)
    shift = steps_per_octave.bit_length() - 1
    step = 1 << max(0, (n - 1).bit_length() - 1 - shift)
    return -(-n // step) * step


def gaussian_silhouettes(fruits: list, camera: Camera, config) -> list:
    """The 'ours' method: each fruit's own Gaussians rendered alone into a square crop around
    them (its principal point shifted, `gsplat_jax.camera.crop_intrinsics`).

    Args:
      fruits: F `FruitGaussians` (or None for a fruit without Gaussians).
      camera: the image's camera.

    Returns:
      F `Silhouette`s (None where the fruit covers no pixel of the image).
    """
    K = np.asarray(camera.K, np.float64)
    pose = np.asarray(camera.cam_from_world, np.float64)
    out = []
    for fg in fruits:
        out.append(None if fg is None else _render_one(fg, K, pose, camera, config))
    return out


ALONE_TILE = 16  # tile size of the fruit-alone renders


def alone_capacity(num_gaussians: int, side: int) -> int:
    """A (tile, Gaussian) buffer that no render of `num_gaussians` into a side x side crop can
    overflow: every Gaussian in every fine tile, and COARSE_SHARE x every coarse tile (the
    coarse buffer is capacity // COARSE_SHARE long; `gsplat_jax.binning.count_intersections`)."""
    fine = binning.tile_grid(side, side, ALONE_TILE)
    coarse = binning.tile_grid(side, side, ALONE_TILE * binning.SUBTILES)
    tiles = max(fine[0] * fine[1], binning.COARSE_SHARE * coarse[0] * coarse[1])
    return rendering.round_up_capacity(tiles * num_gaussians)


@functools.partial(jax.jit, static_argnames=("side", "mode", "near"))
def _alone_render(means, quats, scales, opacities, pose, K, *, side, mode, near):
    """One fruit's Gaussians [G] rendered alone into a side x side crop (intrinsics K): one
    compiled program per (G, side), its buffer `alone_capacity`, so that a build labelling
    thousands of images compiles a handful. -> depth [side, side, 1], alpha [side, side, 1],
    overflow (a bool array, always False)."""
    depth, alpha, info = rendering.rasterization(
        means, quats, scales, opacities, jnp.zeros((means.shape[0], 1), jnp.float32), pose, K,
        width=side, height=side, render_mode=mode, near_plane=near, tile_size=ALONE_TILE,
        capacity=alone_capacity(means.shape[0], side),
    )  # fmt: skip
    return depth, alpha, info["overflow"]


def _render_one(fg: FruitGaussians, K, pose, camera: Camera, config) -> Silhouette | None:
    live = fg.opacities > 0
    cam = fg.means[live] @ pose[:3, :3].T + pose[:3, 3]
    front = cam[:, 2] > config.near_m
    if not np.any(front):
        return None
    cam = cam[front]
    uv = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    reach = 2.0 * fg.scales[live][front].max(-1) * K[0, 0] / cam[:, 2]
    reach = np.minimum(reach, config.max_margin_px) + config.crop_margin_px
    x0 = max(int(np.floor((uv[:, 0] - reach).min())), 0)
    y0 = max(int(np.floor((uv[:, 1] - reach).min())), 0)
    x1 = min(int(np.ceil((uv[:, 0] + reach).max())), camera.width)
    y1 = min(int(np.ceil((uv[:, 1] + reach).max())), camera.height)
    if x1 <= x0 or y1 <= y0:
        return None
    # Sides are powers of 2: a build compiles ~5 of them (~3.5 s each on the 2-core CPU),
    # where 2 steps an octave compiled ~10; a render of a few dozen Gaussians into a crop up to
    # twice the fruit's size costs milliseconds. The side is a function of the crop alone (a
    # crop's render depends on its size through the projection's frustum clamp).
    side = _round_up(max(x1 - x0, y1 - y0), steps_per_octave=1, minimum=16)
    crop_K = crop_intrinsics(K, x0, y0)
    depth, alpha, overflow = _alone_render(
        fg.means, fg.quats, fg.scales, fg.opacities, np.asarray(pose, np.float32),
        np.asarray(crop_K, np.float32), side=side, mode=_depth_mode(config),
        near=float(config.near_m),
    )  # fmt: skip
    if bool(overflow):  # cannot happen: the buffer holds every (tile, Gaussian) pair
        raise RuntimeError(f"fruit-alone render overflowed its buffer (side {side})")
    h, w = y1 - y0, x1 - x0
    # Sliced on the host: slicing a device array compiles a program per (h, w).
    alpha = np.asarray(alpha)[:h, :w, 0]
    mask = alpha > config.alpha_threshold
    if not mask.any():
        return None
    depth = np.where(mask, np.asarray(depth)[:h, :w, 0], np.inf).astype(np.float32)
    return Silhouette(x0, y0, mask, depth, alpha.astype(np.float32))


def ellipsoid_silhouettes(boxes, camera: Camera, config) -> list:
    """The 'ours' method with `silhouette='ellipsoid'`: each fruit as the ellipsoid inscribed in
    its 3D box, ray-cast exactly through the pixel centres (+0.5) of a crop around it.

    Args:
      boxes: F world-frame boxes (`freshnet_jax.geometry.Boxes`: centers [F, 3], sizes
        [F, 3], rotations [F, 3, 3]); the ellipsoid's semi-axes are size / 2 along the
        rotation's columns.
      camera: the image's camera.

    Returns:
      F `Silhouette`s: mask, depth the camera-frame z where each pixel's ray enters the
      ellipsoid (None where no ray enters it in front of `near_m` inside the image).
    """
    K = np.asarray(camera.K, np.float64)
    pose = np.asarray(camera.cam_from_world, np.float64)
    centers = np.asarray(boxes.centers, np.float64) @ pose[:3, :3].T + pose[:3, 3]
    rotations = pose[:3, :3] @ np.asarray(boxes.rotations, np.float64)
    semi = np.asarray(boxes.sizes, np.float64) / 2
    return [
        _ellipsoid_one(c, r, s, K, camera.width, camera.height, float(config.near_m))
        for c, r, s in zip(centers, rotations, semi, strict=True)
    ]


def sphere_image_bounds(centers, radii, K):
    """Pixel bounds of spheres wholly in front of the camera (z - r > 0).

    centers: [..., 3] camera frame; radii: [...]; K [3, 3]. -> (u, v, su, sv), each [...]:
    every point of a sphere projects inside (u +- su, v +- sv), (u, v) its centre's projection.
    For a point p = c + d, |d| <= r: |p_x / p_z - x / z| = |z d_x - x d_z| / (z (z + d_z))
    <= r (z + |x|) / (z (z - r)), the same for y.
    """
    c, r = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    su = K[0, 0] * r * (z + np.abs(x)) / (z * (z - r))
    sv = K[1, 1] * r * (z + np.abs(y)) / (z * (z - r))
    return K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2], su, sv


def _ellipsoid_one(center, rotation, semi, K, width: int, height: int, near: float):
    """One ellipsoid (camera-frame center [3], rotation [3, 3], semi-axes [3]) -> Silhouette."""
    r = float(semi.max())
    x, y, z = center
    if z + r <= near or r <= 0:
        return None
    if z - r > near:  # a crop that holds the bounding sphere's whole image
        u, v, su, sv = sphere_image_bounds(center, r, K)
        x0, x1 = max(int(np.floor(u - su)), 0), min(int(np.ceil(u + su)) + 1, width)
        y0, y1 = max(int(np.floor(v - sv)), 0), min(int(np.ceil(v + sv)) + 1, height)
    else:  # straddles the near plane: the whole image
        x0, y0, x1, y1 = 0, 0, width, height
    if x1 <= x0 or y1 <= y0:
        return None
    cols, rows = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
    d = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], -1)
    # The ray t d (t: camera z) in the ellipsoid's unit-sphere frame: t a - b, |t a - b| = 1.
    a = (d @ rotation) / semi
    b = (rotation.T @ center) / semi
    qa, qb, qc = (a * a).sum(-1), -2.0 * (a @ b), b @ b - 1.0
    disc = qb * qb - 4.0 * qa * qc
    entry = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
    mask = (disc > 0) & (entry > near)
    if not mask.any():
        return None
    return Silhouette(x0, y0, mask, np.where(mask, entry, np.inf).astype(np.float32))


def check_silhouette(config) -> str:
    """config.silhouette if it is one of SILHOUETTES (and 'share' visibility comes with
    'gaussians'), else ValueError naming the setting."""
    kind = config.silhouette
    if kind not in SILHOUETTES:
        raise ValueError(f"labels.silhouette must be one of {SILHOUETTES}, got {kind!r}")
    if kind != "gaussians" and config.visibility == "share":
        raise ValueError("labels.visibility 'share' needs labels.silhouette 'gaussians'")
    return kind


def silhouettes(method: str, camera: Camera, config, *, points_cam=None, gaussians=None,
                boxes=None) -> list:  # fmt: skip
    """Dispatches to the configured method: 'paper' (points_cam: F camera-frame point arrays)
    or 'ours' (boxes: the F fruits' world `Boxes` for 'ellipsoid'; gaussians: their F
    `FruitGaussians` or None for 'gaussians')."""
    if method == "paper":
        return point_silhouettes(points_cam, camera.K, camera.width, camera.height, config)
    if method != "ours":
        raise ValueError(f"occlusion method must be one of {METHODS}, got {method!r}")
    if check_silhouette(config) == "ellipsoid":
        if boxes is None:
            raise ValueError("occlusion method 'ours' with silhouette 'ellipsoid' needs the boxes")
        return ellipsoid_silhouettes(boxes, camera, config)
    if gaussians is None:
        raise ValueError("occlusion method 'ours' with silhouette 'gaussians' needs the splat")
    return gaussian_silhouettes(gaussians, camera, config)


# --------------------------------------------------------------------------- rates


def rates(sils: list, scene: SceneDepth, config, index=None):
    """Occlusion of each fruit from its silhouette and the full splat's render; for 'ours'
    with `colour_refine` and `scene.image` given, the depth test's edges then moved to the
    image's (`orchard.colour_refine`).

    Args:
      sils: F `Silhouette`s or None.
      scene: `scene_depth(...)` of the image.
      index: [F] the fruits' indices in `scene.fruit_index` (the owner numbering); needed for
        'ours' silhouettes with `config.visibility == 'share'`.

    Returns:
      occlusion [F] in [0, 1] (nan where None), fruit_px [F] int (s_T), bbox [F, 4] float
      (x0, y0, x1, y1 pixel edges of the silhouette, end exclusive; nan where None),
      occluded: F masks [h, w] bool (or None), aligned with the silhouettes.
    """
    n = len(sils)
    occ = np.full(n, np.nan)
    px = np.zeros(n, np.int64)
    box = np.full((n, 4), np.nan)
    occluded = [None] * n
    tol = float(config.depth_tolerance_m)
    for f, s in enumerate(sils):
        if s is None:
            continue
        h, w = s.mask.shape
        win = (slice(s.y0, s.y0 + h), slice(s.x0, s.x0 + w))
        if s.alpha is not None and config.visibility == "share":
            if scene.fruit_weight is None or index is None:
                raise ValueError("visibility 'share' needs scene_depth(..., owner) and index")
            mine = np.abs(scene.fruit_index[win] - (index[f] + 1)) < 0.5
            share = np.where(mine, scene.fruit_weight[win], 0.0) / np.maximum(s.alpha, 1e-6)
            occluded[f] = s.mask & (share < config.min_share)
        elif s.alpha is None or config.visibility == "depth":
            with np.errstate(invalid="ignore"):  # inf - inf off the mask
                occluded[f] = s.mask & (s.depth - scene.depth[win] > tol)
        else:
            raise ValueError(f"visibility must be 'share' or 'depth', got {config.visibility!r}")
    if config.method == "ours" and config.colour_refine and scene.image is not None:
        occluded = colour_refine.refine(scene.image, sils, occluded, config)
    for f, s in enumerate(sils):
        if s is None:
            continue
        px[f] = int(s.mask.sum())
        occ[f] = occluded[f].sum() / max(px[f], 1)
        ys, xs = np.nonzero(s.mask)
        box[f] = [s.x0 + xs.min(), s.y0 + ys.min(), s.x0 + xs.max() + 1, s.y0 + ys.max() + 1]
    return occ, px, box, occluded


# --------------------------------------------------------------------------- report


def occlusion_report(estimates, truths, unoccluded_below: float = 0.02) -> dict:
    """Agreement of estimated and true occlusion rates (both [L] in [0, 1]).

    Returns:
      dict(mae, bias (mean estimate - truth), mean_on_unoccluded (mean estimate where the
      truth <= `unoccluded_below`), in percentage points, and n_labels, n_unoccluded).
    """
    est = np.asarray(estimates, np.float64)
    tru = np.asarray(truths, np.float64)
    if est.shape != tru.shape or est.ndim != 1:
        raise ValueError(f"occlusion_report: estimates {est.shape} and truths {tru.shape}")
    if not len(est):
        raise ValueError("occlusion_report: no labels")
    clear = tru <= unoccluded_below
    return dict(
        mae=float(100 * np.mean(np.abs(est - tru))),
        bias=float(100 * np.mean(est - tru)),
        mean_on_unoccluded=float(100 * est[clear].mean()) if clear.any() else float("nan"),
        n_labels=int(len(est)),
        n_unoccluded=int(clear.sum()),
    )


def write_report(path, reports: dict) -> None:
    """Writes {method: occlusion_report(...)} as JSON, atomically."""
    atomic.write_json(path, reports, indent=1)


def write_scatter(path, results: dict) -> None:
    """Scatter plot of estimated vs true occlusion (%), one panel per method.

    results: {method: (estimates [L], truths [L])}; the PNG is written atomically.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.2), squeeze=False)
    for ax, (name, (est, tru)) in zip(axes[0], results.items(), strict=True):
        est, tru = 100 * np.asarray(est), 100 * np.asarray(tru)
        r = occlusion_report(est / 100, tru / 100)
        ax.scatter(tru, est, s=4, alpha=0.4)
        ax.plot([0, 100], [0, 100], "k--", lw=0.8)
        ax.set(xlim=(0, 100), ylim=(0, 100), xlabel="true occlusion (%)")
        ax.set_ylabel("estimated occlusion (%)")
        ax.set_title(f"{name}: mae {r['mae']:.1f}, bias {r['bias']:+.1f} (n={r['n_labels']})")
    fig.tight_layout()
    try:
        with atomic.writing(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
