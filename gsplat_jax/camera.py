"""Pinhole cameras in the OpenCV/COLMAP frame (x right, y down, z forward).

One convention everywhere: a pose is `cam_from_world` (world -> camera, 4x4), intrinsics are a
3x3 `K`, pixel centres sit at +0.5 (pixel (0, 0) covers [0, 1) x [0, 1)). The geometry helpers
take `xnp` (numpy or jax.numpy) so that the same code serves data preparation and jitted code.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """One pinhole camera.

    Attributes:
      K: [3, 3] intrinsics (fx, fy, cx, cy; no skew).
      cam_from_world: [4, 4] world -> camera rigid transform.
      width: image width in pixels (static).
      height: image height in pixels (static).
    """

    K: jax.Array
    cam_from_world: jax.Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))

    @property
    def center(self) -> jax.Array:
        """[3] camera centre in world coordinates."""
        return camera_center(self.cam_from_world, xnp=jnp)


def camera_center(cam_from_world, xnp=np):
    """Camera centre in world coordinates, -R^T t. cam_from_world: [..., 4, 4] -> [..., 3]."""
    rot = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3]
    return -xnp.einsum("...ji,...j->...i", rot, t)


def transform_points(points, cam_from_world, xnp=np):
    """Rigidly transform points. points: [..., 3], cam_from_world: [4, 4] -> [..., 3]."""
    return points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]


def project_points(points_cam, K, xnp=np):
    """Pinhole projection of camera-frame points. points_cam: [..., 3] -> (uv [..., 2], z [...]).

    `uv` are continuous pixel coordinates (pixel centres at +0.5). Points with z <= 0 get
    non-finite-free but meaningless uv; mask them with `z > 0`.
    """
    z = points_cam[..., 2]
    safe_z = xnp.where(xnp.abs(z) > 1e-12, z, 1e-12)
    u = K[0, 0] * points_cam[..., 0] / safe_z + K[0, 2]
    v = K[1, 1] * points_cam[..., 1] / safe_z + K[1, 2]
    return xnp.stack([u, v], axis=-1), z


def look_at(eye, target, up=(0.0, 0.0, 1.0), xnp=np):
    """cam_from_world [4, 4] of a camera at `eye` looking at `target`, image-up towards `up`.

    eye, target, up: [3] world coordinates. The camera z axis points at the target, x is
    right and y is down in the image (OpenCV frame).
    """
    eye = xnp.asarray(eye, dtype=xnp.float32)
    target = xnp.asarray(target, dtype=xnp.float32)
    up = xnp.asarray(up, dtype=xnp.float32)
    z = target - eye
    z = z / xnp.linalg.norm(z)
    x = xnp.cross(z, up)
    if xnp is np and np.linalg.norm(x) < 1e-6:
        raise ValueError(f"look_at: the view direction {z} is parallel to up {up}; pass another up")
    x = x / xnp.linalg.norm(x)
    y = xnp.cross(z, x)
    rot = xnp.stack([x, y, z], axis=0)  # rows: camera axes in world coordinates
    t = -rot @ eye
    top = xnp.concatenate([rot, t[:, None]], axis=1)
    return xnp.concatenate([top, xnp.asarray([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype)], axis=0)


def intrinsics(fx, fy, cx, cy, xnp=np):
    """K [3, 3] from focal lengths and principal point (pixels)."""
    return xnp.asarray([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=xnp.float32)


def crop_intrinsics(K, x0, y0, xnp=np):
    """K of the crop whose top-left corner is photo pixel (x0, y0): principal point shifted."""
    offset = xnp.asarray([[0.0, 0.0, x0], [0.0, 0.0, y0], [0.0, 0.0, 0.0]], dtype=K.dtype)
    return K - offset


def scale_intrinsics(K, factor, xnp=np):
    """K of the image resized by `factor` (e.g. 0.25 for a 4x downscale), pixel centres kept."""
    scale = xnp.asarray([[factor, 0.0, 0.0], [0.0, factor, 0.0], [0.0, 0.0, 1.0]], dtype=K.dtype)
    return scale @ K
