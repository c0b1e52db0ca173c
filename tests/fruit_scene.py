"""Hand-built scenes of Gaussian 'fruits' for the label and occlusion tests.

A fruit is a sphere covered by flat Gaussians (tangent discs, like a trained splat's surface),
an occluder a plane of flat Gaussians facing the camera. The camera sits at the origin looking
along +z (identity pose) unless a test says otherwise.
"""

from __future__ import annotations

import numpy as np

from gsplat_jax import camera as camera_lib
from gsplat_jax import gaussians as gaussians_lib
from gsplat_jax.camera import Camera
from orchard.annotations import FruitCloud


def sphere_points(center, radius: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n Fibonacci points [n, 3] on a sphere and their outward normals [n, 3]."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    normal = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    return np.asarray(center, np.float64) + radius * normal, normal


def _quats_z_to(normal: np.ndarray) -> np.ndarray:
    """[n, 4] wxyz quaternions turning +z onto unit normals [n, 3] (none is exactly -z here)."""
    q = np.stack([1 + normal[:, 2], -normal[:, 1], normal[:, 0], np.zeros(len(normal))], -1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def discs(points, normals, spacing: float, opacity: float = 0.98) -> dict:
    """Flat Gaussians (in-plane std 0.7 spacing, normal std a tenth of that) on points."""
    s = 0.7 * spacing
    n = len(points)
    return dict(
        means=np.asarray(points, np.float32),
        quats=_quats_z_to(np.asarray(normals, np.float64)).astype(np.float32),
        scales=np.tile(np.asarray([s, s, 0.1 * s], np.float32), (n, 1)),
        opacities=np.full(n, opacity, np.float32),
    )


def fruit_discs(center, radius: float = 0.04, n: int = 1200) -> dict:
    pts, nrm = sphere_points(center, radius, n)
    return discs(pts, nrm, spacing=np.sqrt(4 * np.pi * radius**2 / n))


def plane_discs(x_range, y_range, z: float, spacing: float = 0.005) -> dict:
    """A plane z = const of discs facing the camera over x_range x y_range (cell centres)."""
    xs = np.arange(x_range[0] + spacing / 2, x_range[1], spacing)
    ys = np.arange(y_range[0] + spacing / 2, y_range[1], spacing)
    xx, yy = np.meshgrid(xs, ys)
    pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], -1)
    return discs(pts, np.tile([0.0, 0.0, -1.0 + 1e-6], (len(pts), 1)), spacing)


def splat(*parts: dict):
    """Gaussians of the concatenated parts, and each part's index range."""
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    n = len(cat["means"])
    g = gaussians_lib.from_activated(
        cat["means"], cat["quats"], cat["scales"], cat["opacities"], np.full((n, 3), 0.5)
    )
    starts = np.cumsum([0] + [len(p["means"]) for p in parts])
    return g, [np.arange(a, b) for a, b in zip(starts[:-1], starts[1:], strict=True)]


def cloud(fruit_id, center, radius, n, calyx_dir, gaussian_ids=None, tree=0) -> FruitCloud:
    """A fruit's cloud: n points on its sphere; calyx on the sphere along calyx_dir."""
    pts, _ = sphere_points(center, radius, n)
    d = np.asarray(calyx_dir, np.float64)
    calyx = np.asarray(center, np.float64) + radius * d / np.linalg.norm(d)
    return FruitCloud(fruit_id, tree, pts, calyx, None, gaussian_ids)


def camera(width=64, height=64, f=600.0, pose=None) -> Camera:
    K = camera_lib.intrinsics(f, f, width / 2, height / 2).astype(np.float64)
    return Camera(
        K=K, cam_from_world=np.eye(4) if pose is None else pose, width=width, height=height
    )
