"""Labels of one image from the 3D fruit annotations (paper section 2.1.3, "Automated transfer to
image space").

`prepare_fruits` does the per-fruit work once per scene: the world-frame 3D box of every fruit
(`orchard.annotations.fruit_box`: sphere-fit centre, axis towards the calyx) and, for the 'ours'
occlusion method with `silhouette='gaussians'`, the fruit's own Gaussians. `image_labels`
then projects all fruits into one camera:

  - fruits whose bounding sphere misses the frustum are culled; the others get a silhouette,
    the fruit rendered alone (`orchard.occlusion`, 'paper': its z-buffered points, 'ours': the
    ellipsoid inscribed in its 3D box, or its own Gaussians). A fruit with no silhouette pixel
    inside the image gets no label.
  - bbox2d is the box of the pixels the fruit's cloud points project into (pixel edges, end
    exclusive), clipped to the image: the whole fruit, occluded parts included, like the
    paper's boxes from the projected cloud. Measured against the synthetic truth boxes (default
    orchard, 600 x 400 photos, fruits of ~150 px) its mean IoU is 0.79, against 0.63 for the
    box of the 'ours' Gaussian silhouette, which the Gaussians' extent and the renderer's
    0.3 px^2 dilation widen by about a pixel each side.
  - center, size, rotation, axis: the world box expressed in the camera frame
    (`freshnet_jax.geometry.transform_boxes`) with that frame's canonical roll about the axis
    (`geometry.canonical_boxes`, the roll the network's boxes take); pitch and yaw of the
    camera-frame axis.
  - calyx_uv: the projected calyx point; calyx_visible: that pixel is inside the image, the
    calyx is in front of the camera and not more than the occlusion tolerance behind the full
    splat's depth there (other objects or the fruit's own near side hide it otherwise).
  - occlusion, fruit_px: `orchard.occlusion.rates` against the full splat's render.
  - truncation: the fraction of the fruit's image outside the image, from its box
    (`freshnet_jax.geometry.box_truncation`).

The config is `orchard.occlusion.default_config()`. Per image, the caller renders the full splat
once and passes it in (`fruits.owner` is needed only by the 'share' visibility test):

    fruits = prepare_fruits(clouds, splat)             # once per scene
    scene = occlusion.scene_depth(splat, camera, config, fruits.owner)
    labels = image_labels(fruits, camera, scene, config)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from freshnet_jax import geometry
from gsplat_jax.camera import Camera
from gsplat_jax.gaussians import Gaussians
from orchard import occlusion
from orchard.annotations import FruitCloud
from orchard.dataset import Labels


@dataclasses.dataclass
class Fruits:
    """The annotated fruits of a scene, prepared once for labelling many images.

    Attributes:
      ids: [F] fruit ids; trees: [F] tree ids.
      points: F arrays [P_f, 3] world points of each fruit's cloud.
      calyx: [F, 3] world calyx points.
      boxes: world-frame `geometry.Boxes` (centers [F, 3], sizes [F, 3], rotations [F, 3, 3]).
      radius: [F] radius of a sphere around each box (for frustum culling).
      gaussians: F `occlusion.FruitGaussians` (None entries where a fruit has none), or None
        when no splat was given (then only the 'paper' method works).
      owner: [N] int, the fruit index (into these arrays) of each splat Gaussian, -1 for
        none (for `occlusion.scene_depth(..., owner)`), or None without a splat.
    """

    ids: np.ndarray
    trees: np.ndarray
    points: list
    calyx: np.ndarray
    boxes: geometry.Boxes
    radius: np.ndarray
    gaussians: list | None
    owner: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.ids))


def _check_cloud(c: FruitCloud) -> None:
    pts = np.asarray(c.points)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"fruit {c.id}: points must be a non-empty [P, 3], got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"fruit {c.id}: points hold non-finite values")
    if np.asarray(c.calyx).shape != (3,):
        raise ValueError(f"fruit {c.id}: calyx must be [3], got {np.asarray(c.calyx).shape}")
    ids = c.gaussian_ids
    if ids is not None and np.asarray(ids).shape != (len(pts),):
        raise ValueError(f"fruit {c.id}: gaussian_ids must be [{len(pts)}]")


def _own_gaussians(means: np.ndarray, ids, center, points, factor: float) -> np.ndarray:
    """The ids [G] (of a fruit's cloud) whose Gaussians (centres: the splat's means [N, 3])
    are centred within `factor` x the
    fruit's radius (the median distance of its points [P, 3] from its centre [3]) of its
    centre; all of them if none is. A leaf or branch Gaussian that lent the cloud a few points
    near the fruit's surface is not the fruit's: rendered alone it widens the silhouette over
    the leaves in front (on the default orchard's splat, a median of 16 Gaussians a fruit, 5 of
    them such, made truly unoccluded fruits read 16.7% occluded; 7.2% without them, README)."""
    if not len(ids):
        return ids
    radius = np.median(np.linalg.norm(points - center, axis=-1))
    dist = np.linalg.norm(means[ids] - center, axis=-1)
    near = dist <= factor * radius
    return ids[near] if near.any() else ids


def prepare_fruits(
    clouds: list[FruitCloud], splat: Gaussians | None = None, boxes=None, config=None
) -> Fruits:
    """Per-fruit work done once per scene.

    Args:
      clouds: the 3D annotations.
      splat: the full splat; needed by 'ours' with silhouette 'gaussians' (each fruit's
        Gaussians: its cloud's gaussian_ids, or for clouds without ids the Gaussians centred within
        `config.neighbour_radius_m` of its points; of those, the ones `_own_gaussians` keeps).
      boxes: optional F tuples (center [3], size [3], rotation [3, 3], axis [3]) of world boxes;
        default `orchard.annotations.fruit_box(points, calyx)`.
      config: `occlusion.default_config()` (default if None).
    """
    config = occlusion.default_config() if config is None else config
    for c in clouds:
        _check_cloud(c)
    if boxes is None:
        from orchard.annotations import fruit_box

        boxes = [fruit_box(np.asarray(c.points), np.asarray(c.calyx)) for c in clouds]
    if len(boxes) != len(clouds):
        raise ValueError(f"prepare_fruits: {len(boxes)} boxes for {len(clouds)} clouds")
    centers = np.asarray([b[0] for b in boxes], np.float64).reshape(-1, 3)
    sizes = np.asarray([b[1] for b in boxes], np.float64).reshape(-1, 3)
    for c, size in zip(clouds, sizes, strict=True):
        if not (np.all(np.isfinite(size)) and np.all(size > 0)):
            raise ValueError(f"fruit {c.id}: box sizes must be finite and positive, got {size}")
    rotations = np.asarray([b[2] for b in boxes], np.float64).reshape(-1, 3, 3)
    points = [np.asarray(c.points, np.float64) for c in clouds]
    # Sphere around the box and every point (points may stray outside a fitted box).
    radius = np.asarray(
        [
            max(np.linalg.norm(s) / 2, np.linalg.norm(p - ctr, axis=-1).max())
            for s, p, ctr in zip(sizes, points, centers, strict=True)
        ]
    )
    fruit_gs = owner = None
    if splat is not None:
        tree = None
        means = np.asarray(splat.means)
        id_sets = []
        for f, c in enumerate(clouds):
            ids = np.zeros(0, np.int64)
            if c.gaussian_ids is not None:
                ids = np.asarray(c.gaussian_ids, np.int64)
                ids = np.unique(ids[ids >= 0])  # -1: a point drawn from no Gaussian
            if not len(ids):
                if tree is None:
                    from scipy.spatial import cKDTree

                    tree = cKDTree(means)
                ids = occlusion.neighbour_ids(tree, c.points, config.neighbour_radius_m)
            id_sets.append(
                _own_gaussians(means, ids, centers[f], points[f], config.own_radius_factor)
            )
        # One padded size for all fruits: the fruit-alone renders compile once per crop size.
        cap = occlusion.padded_count(max((len(i) for i in id_sets), default=0))
        fruit_gs = [occlusion.fruit_gaussians(splat, i, cap) if len(i) else None for i in id_sets]
        owner = np.full(splat.capacity, -1, np.int64)
        for f, ids in enumerate(id_sets):
            owner[ids] = f
    return Fruits(
        ids=np.asarray([c.id for c in clouds], np.int64),
        trees=np.asarray([c.tree for c in clouds], np.int64),
        points=points,
        calyx=np.asarray([c.calyx for c in clouds], np.float64).reshape(-1, 3),
        boxes=geometry.Boxes(centers, sizes, rotations),
        radius=radius,
        gaussians=fruit_gs,
        owner=owner,
    )


def in_frustum(fruits: Fruits, camera: Camera, near: float) -> np.ndarray:
    """[F] bool: the fruit's bounding sphere, doubled (room for its Gaussians' footprints), may
    reach the image (`occlusion.sphere_image_bounds`)."""
    pose = np.asarray(camera.cam_from_world, np.float64)
    K = np.asarray(camera.K, np.float64)
    c = fruits.boxes.centers @ pose[:3, :3].T + pose[:3, 3]
    r = 2.0 * fruits.radius
    z = c[:, 2]
    ahead = z + r > near
    close = z - r <= near  # straddles the near plane: keep, the silhouette decides
    zs = np.where(close, z + 2 * r + 1.0, z)  # placeholders for `close`, decided above
    u, v, su, sv = occlusion.sphere_image_bounds(np.stack([c[:, 0], c[:, 1], zs], -1), r, K)
    overlaps = (u + su >= 0) & (u - su <= camera.width) & (v + sv >= 0) & (v - sv <= camera.height)
    return ahead & (close | overlaps)


def image_labels(fruits: Fruits, camera: Camera, scene: occlusion.SceneDepth, config) -> Labels:
    """The labels of one image (see the module docstring).

    Args:
      fruits: `prepare_fruits(...)`.
      camera: the image's camera (a photo, a patch of one, or a novel view).
      scene: `occlusion.scene_depth(splat, camera, config[, fruits.owner])`, the full splat's
        render.
      config: `occlusion.default_config()` (method, depth_tolerance_m, ...).

    Returns:
      `orchard.dataset.Labels` of the fruits with at least one pixel in the image, in the
      order of `fruits`.
    """
    if scene.depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"image_labels: scene depth {scene.depth.shape} does not match the camera "
            f"({camera.height}, {camera.width})"
        )
    cand = np.nonzero(in_frustum(fruits, camera, config.near_m))[0]
    if not len(cand):
        return Labels.empty()
    pose = np.asarray(camera.cam_from_world, np.float64)
    K = np.asarray(camera.K, np.float64)
    counts = np.asarray([len(fruits.points[i]) for i in cand])
    stacked = np.concatenate([fruits.points[i] for i in cand]) @ pose[:3, :3].T + pose[:3, 3]
    pts_cam = np.split(stacked, np.cumsum(counts)[:-1])
    gs = None if fruits.gaussians is None else [fruits.gaussians[i] for i in cand]
    sils = occlusion.silhouettes(
        config.method, camera, config, points_cam=pts_cam, gaussians=gs,
        boxes=fruits.boxes.take(cand),
    )  # fmt: skip
    occ, fruit_px, sil_box, _ = occlusion.rates(sils, scene, config, index=cand)
    bbox = _point_boxes(stacked, np.repeat(np.arange(len(cand)), counts), len(cand), K, camera)
    bbox = np.where(np.isnan(bbox), sil_box, bbox)
    keep = fruit_px > 0
    idx = cand[keep]
    if not len(idx):
        return Labels.empty()
    boxes = geometry.canonical_boxes(geometry.transform_boxes(fruits.boxes.take(idx), pose))
    axis = boxes.axes
    pitch, yaw = geometry.pitch_yaw_from_axis(axis)
    calyx_uv, calyx_visible = calyx_pixels(fruits.calyx[idx], pose, K, camera, scene.depth, config)
    return Labels(
        fruit_id=fruits.ids[idx],
        tree=fruits.trees[idx],
        bbox2d=bbox[keep],
        center=boxes.centers,
        size=boxes.sizes,
        rotation=boxes.rotations,
        axis=axis,
        pitch=np.asarray(pitch),
        yaw=np.asarray(yaw),
        calyx_uv=calyx_uv,
        calyx_visible=calyx_visible,
        occlusion=occ[keep],
        fruit_px=fruit_px[keep],
        truncation=geometry.box_truncation(
            boxes.centers, boxes.sizes, boxes.rotations, K, camera.width, camera.height
        ),
    )


def _point_boxes(points_cam, fruit, n: int, K, camera: Camera, near: float = 1e-6):
    """[n, 4] boxes (x0, y0, x1, y1) of the pixels the fruits' points fall in (pixel edges, end
    exclusive), clipped to the image; nan for a fruit without a point in front of the camera
    or whose points all fall outside the image (the silhouette's box stands in).
    points_cam [P, 3] camera frame, fruit [P] their fruit index in [0, n)."""
    front = points_cam[:, 2] > near
    p, fruit = points_cam[front], fruit[front]
    u = np.floor(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2])
    v = np.floor(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2])
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    np.minimum.at(lo, fruit, np.stack([u, v], -1))
    np.maximum.at(hi, fruit, np.stack([u, v], -1) + 1)
    size = np.asarray([camera.width, camera.height], np.float64)
    box = np.concatenate([np.clip(lo, 0, size), np.clip(hi, 0, size)], -1)
    inside = (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])  # false too where lo is inf
    return np.where(inside[:, None], box, np.nan)


def calyx_pixels(calyx_world, pose, K, camera, depth, config):
    """calyx_uv [L, 2] and calyx_visible [L] of calyx points [L, 3] (world) in an image (see
    the module docstring). camera: anything with width and height; depth: [H, W] the image's
    depth (inf where nothing is seen); config: near_m, depth_tolerance_m."""
    c = calyx_world @ pose[:3, :3].T + pose[:3, 3]
    z = c[:, 2]
    zs = np.where(z > config.near_m, z, 1.0)
    uv = np.stack([K[0, 0] * c[:, 0] / zs + K[0, 2], K[1, 1] * c[:, 1] / zs + K[1, 2]], -1)
    col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = (z > config.near_m) & (col >= 0) & (col < camera.width)
    inside &= (row >= 0) & (row < camera.height)
    full = depth[np.clip(row, 0, camera.height - 1), np.clip(col, 0, camera.width - 1)]
    visible = inside & (z - full <= config.depth_tolerance_m)
    return uv, visible
