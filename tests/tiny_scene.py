"""A tiny posed-photo scene for trainer tests, rendered from known Gaussians.

`make_tiny_scene(root)` writes `root/images/view_XX.png` (48 x 32, rendered with
`gsplat_jax.rasterization` from a few hundred random Gaussians on a black background) and a
COLMAP model in `root/sparse/0` (PINHOLE cameras, cam_from_world poses on a wavy ring around the
Gaussians, and SfM points = the Gaussian centres plus noise, with their colours), the layout
that `gsplat_jax.io.load_colmap` and the trainer read.
"""

from __future__ import annotations

import dataclasses
import pathlib

import cv2
import jax.numpy as jnp
import numpy as np
import pycolmap

from gsplat_jax import sh as sh_lib
from gsplat_jax.camera import intrinsics, look_at
from gsplat_jax.rendering import rasterization

WIDTH, HEIGHT = 48, 32
FOCAL = 52.0
NUM_VIEWS = 10
NUM_GAUSSIANS = 300
RADIUS = 3.0


@dataclasses.dataclass(frozen=True)
class TinyScene:
    """What `make_tiny_scene` wrote. poses: [V, 4, 4] cam_from_world; K: [3, 3];
    means [G, 3], scales [G, 3], opacities [G], rgb [G, 3] of the true Gaussians; points [G, 3],
    colors [G, 3] uint8: the SfM points written into the model."""

    root: pathlib.Path
    names: tuple[str, ...]
    poses: np.ndarray
    K: np.ndarray
    means: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    rgb: np.ndarray
    points: np.ndarray
    colors: np.ndarray


def ring_poses(num_views: int = NUM_VIEWS, radius: float = RADIUS) -> np.ndarray:
    """[V, 4, 4] cameras on a ring around the origin, at varying heights, looking at it."""
    angles = np.linspace(0.0, 2.0 * np.pi, num_views, endpoint=False)
    heights = 0.8 * np.sin(3.0 * angles)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), heights], axis=-1)
    return np.stack([look_at(eye, (0.0, 0.0, 0.0)).astype(np.float64) for eye in eyes])


def render_views(means, scales, opacities, rgb, poses, K) -> list[np.ndarray]:
    """uint8 [H, W, 3] renders (SH degree 0, black background) of isotropic Gaussians."""
    n = len(means)
    quats = np.tile(np.float32([1.0, 0.0, 0.0, 0.0]), (n, 1))
    sh = sh_lib.rgb_to_sh0(np.asarray(rgb, np.float32))[:, None, :]
    images = []
    for pose in poses:
        out, _, _ = rasterization(
            jnp.asarray(means, jnp.float32), jnp.asarray(quats), jnp.asarray(scales, jnp.float32),
            jnp.asarray(opacities, jnp.float32), jnp.asarray(sh), jnp.asarray(pose, jnp.float32),
            jnp.asarray(K), width=WIDTH, height=HEIGHT, sh_degree=0, tile_size=8,
            backgrounds=jnp.zeros(3),
        )  # fmt: skip
        images.append((np.clip(np.asarray(out), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
    return images


def write_colmap_model(model_dir, names, poses, K, points, colors) -> None:
    """A binary COLMAP model: one PINHOLE camera, images with poses, points with colours."""
    rec = pycolmap.Reconstruction()
    params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(camera_id=1, model="PINHOLE", width=WIDTH, height=HEIGHT, params=params)
    )
    for i, (name, pose) in enumerate(zip(names, poses, strict=True)):
        image = pycolmap.Image(name=name, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(pose[:3], np.float64)))
    for xyz, rgb in zip(points, colors, strict=True):
        rec.add_point3D(np.asarray(xyz, np.float64), pycolmap.Track(), rgb)
    model_dir = pathlib.Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(model_dir))


def make_tiny_scene(root, seed: int = 0, point_noise: float = 0.02) -> TinyScene:
    """Writes root/images and root/sparse/0 (see the module docstring)."""
    root = pathlib.Path(root)
    rng = np.random.default_rng(seed)
    g = NUM_GAUSSIANS
    direction = rng.normal(size=(g, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    means = direction * 0.7 * rng.uniform(0.0, 1.0, (g, 1)) ** (1.0 / 3.0)  # uniform in a ball
    scales = np.repeat(rng.uniform(0.04, 0.1, (g, 1)), 3, axis=1)
    opacities = rng.uniform(0.5, 0.95, g)
    rgb = rng.uniform(0.05, 0.95, (g, 3))
    poses = ring_poses()
    K = intrinsics(FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2)
    names = tuple(f"view_{i:02d}.png" for i in range(len(poses)))
    (root / "images").mkdir(parents=True, exist_ok=True)
    images = render_views(means, scales, opacities, rgb, poses, K)
    for name, image in zip(names, images, strict=True):
        cv2.imwrite(str(root / "images" / name), image[..., ::-1])
    points = means + rng.normal(scale=point_noise, size=means.shape)
    colors = (rgb * 255.0 + 0.5).astype(np.uint8)
    write_colmap_model(root / "sparse" / "0", names, poses, K, points, colors)
    return TinyScene(root, names, poses, K, means, scales, opacities, rgb, points, colors)


def train_config(data, max_steps: int = 150, **overrides):
    """The smoke training config adjusted to the tiny scene: 3 of the 10 views held out
    (test_every 4), capacity 2000, 8-px tiles, MCMC refines at steps 40, 80, 120."""
    from configs import train_splat

    c = train_splat.get_config("smoke")
    c.data = str(data)
    c.test_every = 4
    c.max_steps = max_steps
    c.cap_max = 2000
    c.tile_size = 8
    c.log_every_steps = 10
    c.checkpoint_every_steps = 30
    c.mcmc.update(refine_start_steps=20, refine_every_steps=40, refine_stop_steps=140)
    c.update(overrides)
    return c


def restore_final_state(config, workdir):
    """The latest checkpoint of a training run in `workdir` (a `TrainState`), restored as the
    trainer restores it (`train.latest_state`)."""
    import os

    from gsplat_jax import train
    from gsplat_jax.io import scene_extent
    from gsplat_jax.train_state import checkpoint_manager

    scene = train.load_scene(config)
    manager = checkpoint_manager(os.path.join(workdir, "checkpoints"), config)
    try:
        return train.latest_state(manager, config, scene, scene_extent(scene))
    finally:
        manager.close()
