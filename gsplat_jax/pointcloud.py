"""Splat -> dense point cloud (the 3DGS-to-PC idea), and cropping by oriented boxes.

A trained splat is turned into a dense coloured point cloud by drawing points from the
Gaussians themselves: Gaussian i gets a number of points proportional to its weight

  w_i = opacity_i * pi * s_a s_b        ("area", default: the two largest std devs s_a >= s_b)
  w_i = opacity_i * 4/3 pi s_a s_b s_c  ("volume")

(near-transparent ones, opacity < min_opacity, and dead slots get none), and each of its points
is mu_i + R_i diag(s_i) z with z a standard normal truncated to |z| <= max_sigma (Mahalanobis
radius). Point k's randomness depends only on (seed, k), so the result does not depend on the
chunk size that bounds the working memory. Colours are the Gaussians' SH DC colours, or, given
cameras, the colour rendered at the point's pixel in the camera that sees it closest.

A point cloud is plain numpy (data preparation, not jitted): `PointCloud`.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from gsplat_jax import rendering
from gsplat_jax import sh as sh_lib
from gsplat_jax.camera import Camera
from gsplat_jax.gaussians import Gaussians
from gsplat_jax.io import atomic, ply

WEIGHTINGS = ("area", "volume")


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """A coloured point cloud.

    Attributes:
      points: [P, 3] float32 world positions (metres).
      colors: [P, 3] float32 RGB in [0, 1].
      gaussian_ids: [P] int64 index of the Gaussian slot each point was drawn from (-1: none).
    """

    points: np.ndarray
    colors: np.ndarray
    gaussian_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def take(self, index) -> PointCloud:
        """The sub-cloud of a boolean mask [P] or an index array."""
        return PointCloud(self.points[index], self.colors[index], self.gaussian_ids[index])


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """[N, 4] wxyz (unnormalised) -> [N, 3, 3] rotation matrices (numpy)."""
    q = np.asarray(quats, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def gaussian_weights(
    gaussians: Gaussians, weighting: str = "area", min_opacity: float = 0.05
) -> np.ndarray:
    """[N] float64 sampling weights (module docstring); 0 for dead or near-transparent slots."""
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    opac = np.asarray(gaussians.opacities, np.float64)
    s = np.sort(np.exp(np.asarray(gaussians.log_scales, np.float64)), axis=-1)[:, ::-1]
    size = np.pi * s[:, 0] * s[:, 1] if weighting == "area" else 4 / 3 * np.pi * s.prod(-1)
    w = opac * size
    return np.where(np.asarray(gaussians.alive, bool) & (opac >= min_opacity), w, 0.0)


def allocate_counts(weights: np.ndarray, num_points: int) -> np.ndarray:
    """[N] int64 point counts proportional to weights [N], summing exactly to num_points
    (largest remainders; ties to the lower index)."""
    w = np.asarray(weights, np.float64)
    total = w.sum()
    if num_points < 0:
        raise ValueError(f"num_points must be >= 0, got {num_points}")
    if num_points and not total > 0:
        raise ValueError("no Gaussian has positive weight (all dead or near-transparent)")
    if not num_points:
        return np.zeros(len(w), np.int64)
    share = w * (num_points / total)
    counts = np.floor(share).astype(np.int64)
    short = num_points - int(counts.sum())
    if short > 0:
        order = np.argsort(-(share - counts), kind="stable")
        counts[order[:short]] += 1
    return counts


def _chi3_cdf(r):
    """P(|z| <= r) for z ~ N(0, I_3)."""
    return jax.scipy.special.erf(r / jnp.sqrt(2.0)) - jnp.sqrt(2.0 / jnp.pi) * r * jnp.exp(
        -0.5 * r * r
    )


@functools.partial(jax.jit, static_argnames=("max_sigma",))
def _standard_offsets(key, index, *, max_sigma: float):
    """[C, 3] truncated standard normal draws (|z| <= max_sigma) of points `index` [C]:
    uniform direction, radius by inverting the chi(3) CDF (bisection)."""

    def one(i):
        k = jax.random.fold_in(key, i)
        d = jax.random.normal(k, (3,))
        u = jax.random.uniform(jax.random.fold_in(k, 1)) * _chi3_cdf(max_sigma)
        return d / jnp.maximum(jnp.linalg.norm(d), 1e-12), u

    dirs, u = jax.vmap(one)(index)
    lo, hi = jnp.zeros_like(u), jnp.full_like(u, max_sigma)
    for _ in range(32):
        mid = 0.5 * (lo + hi)
        below = _chi3_cdf(mid) < u
        lo, hi = jnp.where(below, mid, lo), jnp.where(below, hi, mid)
    return dirs * (0.5 * (lo + hi))[:, None]


def dc_colors(gaussians: Gaussians) -> np.ndarray:
    """[N, 3] float32 SH DC colour of each slot, clipped to [0, 1]."""
    return np.clip(sh_lib.sh0_to_rgb(np.asarray(gaussians.sh[:, 0], np.float32)), 0.0, 1.0)


def sample_points(
    gaussians: Gaussians,
    num_points: int,
    seed: int = 0,
    cameras: list[Camera] | None = None,
    *,
    weighting: str = "area",
    min_opacity: float = 0.05,
    max_sigma: float = 2.0,
    chunk_size: int = 1 << 20,
    depth_tolerance: float = 0.02,
) -> PointCloud:
    """Dense point cloud drawn from the Gaussians (module docstring).

    Args:
      gaussians: [N] slots (dead ones are skipped).
      num_points: P, the exact number of points returned.
      seed: int seed (or a jax PRNG key); point k depends only on (seed, k).
      cameras: optional cameras whose renders colour the points (`render_colors`); points no
        camera sees keep their Gaussian's DC colour.
      weighting: "area" or "volume"; min_opacity: Gaussians below get no points.
      max_sigma: truncation radius of the draws, in standard deviations (Mahalanobis).
      chunk_size: points drawn per step (bounds the working memory).
      depth_tolerance: metres, the visibility test of `render_colors`.

    Returns:
      PointCloud with P points, grouped by Gaussian in slot order.
    """
    counts = allocate_counts(gaussian_weights(gaussians, weighting, min_opacity), num_points)
    ids = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    key = jax.random.PRNGKey(seed) if isinstance(seed, int | np.integer) else seed
    means = np.asarray(gaussians.means, np.float32)
    # Columns of R diag(s): the draw is mu + (R diag(s)) z.
    rs = quat_to_rotmat(gaussians.quats) * np.exp(np.asarray(gaussians.log_scales))[:, None, :]
    rs = rs.astype(np.float32)
    points = np.empty((num_points, 3), np.float32)
    chunk = min(int(chunk_size), 1 << max(num_points - 1, 1).bit_length())  # fixed: one compile
    for start in range(0, num_points, chunk):
        stop = min(start + chunk, num_points)
        index = np.arange(start, start + chunk, dtype=np.uint32)
        z = np.asarray(_standard_offsets(key, index, max_sigma=float(max_sigma)))[: stop - start]
        g = ids[start:stop]
        points[start:stop] = means[g] + np.einsum("pij,pj->pi", rs[g], z)
    colors = dc_colors(gaussians)[ids]
    if cameras:
        colors = render_colors(points, gaussians, cameras, colors, depth_tolerance, chunk_size)
    return PointCloud(points, colors.astype(np.float32), ids)


def render_colors(
    points: np.ndarray,
    gaussians: Gaussians,
    cameras: list[Camera],
    fallback: np.ndarray,
    depth_tolerance: float = 0.02,
    chunk_size: int = 1 << 20,
) -> np.ndarray:
    """[P, 3] colour of each point [P, 3] from the camera that sees it closest.

    A camera sees a point when it projects inside the image, in front of the camera, and its
    z-depth is within `depth_tolerance` of the rendered expected depth there; the colour is the
    rendered RGB at that pixel. Points no camera sees keep `fallback` [P, 3].
    """
    out = np.array(fallback, np.float32, copy=True)
    best = np.full(len(points), np.inf, np.float32)
    for cam in cameras:
        img, _, _ = rendering.render(gaussians, cam, render_mode="RGB+ED")
        img = np.asarray(img)
        rot = np.asarray(cam.cam_from_world, np.float64)[:3, :3]
        t = np.asarray(cam.cam_from_world, np.float64)[:3, 3]
        K = np.asarray(cam.K, np.float64)
        for s in range(0, len(points), chunk_size):
            pc = points[s : s + chunk_size].astype(np.float64) @ rot.T + t
            z = pc[:, 2]
            zs = np.where(z > 1e-6, z, 1.0)
            u = np.floor(K[0, 0] * pc[:, 0] / zs + K[0, 2]).astype(np.int64)
            v = np.floor(K[1, 1] * pc[:, 1] / zs + K[1, 2]).astype(np.int64)
            inside = (z > 1e-6) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            idx = np.nonzero(inside)[0]
            pix = img[v[idx], u[idx]]
            seen = np.abs(pix[:, 3] - z[idx]) <= depth_tolerance
            closer = z[idx] < best[s + idx]
            take = idx[seen & closer]
            out[s + take] = np.clip(pix[seen & closer, :3], 0.0, 1.0)
            best[s + take] = z[take]
    return out


def in_box(points: np.ndarray, center, size, rotation) -> np.ndarray:
    """[P] bool: points [P, 3] inside the oriented box (centre [3], full extents size [3] along
    the columns of rotation [3, 3])."""
    local = (np.asarray(points, np.float64) - np.asarray(center, np.float64)) @ np.asarray(
        rotation, np.float64
    )
    return np.all(np.abs(local) <= np.asarray(size, np.float64) / 2, axis=-1)


def crop_gaussians(
    gaussians: Gaussians, center, size, rotation, keep_capacity: bool = False
) -> Gaussians:
    """The alive Gaussians whose centres lie inside an oriented box (see `in_box`).

    keep_capacity=False (default): a smaller pytree holding only those slots, in slot order.
    keep_capacity=True: the same N slots with the others marked dead (for fixed jit shapes).
    """
    mask = np.asarray(gaussians.alive, bool) & in_box(
        np.asarray(gaussians.means), center, size, rotation
    )
    if keep_capacity:
        return dataclasses.replace(gaussians, alive=jnp.asarray(mask))
    idx = np.nonzero(mask)[0]
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[idx]), gaussians)


def crop_points(cloud: PointCloud, center, size, rotation) -> PointCloud:
    """The points of `cloud` inside an oriented box (see `in_box`)."""
    return cloud.take(in_box(cloud.points, center, size, rotation))


def ids_path(path) -> str:
    """Sidecar of a cloud PLY holding its Gaussian ids: `NAME.ply` -> `NAME.gaussian_ids.npy`."""
    path = os.fspath(path)
    return (path[:-4] if path.endswith(".ply") else path) + ".gaussian_ids.npy"


def write_point_cloud(path, cloud: PointCloud, write_ids: bool = True) -> None:
    """Writes the cloud as a binary PLY (x y z float, red green blue uchar; CloudCompare and
    MeshLab open it) and, if write_ids, its Gaussian ids as int64 to `ids_path(path)`; both
    atomically."""
    target = ids_path(path)
    if not write_ids and os.path.exists(target):  # a stale sidecar would be read as its ids
        os.remove(target)
    ply.write_points_ply(path, cloud.points, cloud.colors)
    if write_ids:
        with atomic.writing(target) as tmp, open(tmp, "xb") as f:
            np.save(f, np.asarray(cloud.gaussian_ids, np.int64))


def read_point_cloud(path) -> PointCloud:
    """Reads a cloud PLY (colours -> float [0, 1]) and its ids sidecar if present (else -1)."""
    points, colors = ply.read_points_ply(path)
    sidecar = ids_path(path)
    if os.path.exists(sidecar):
        ids = np.load(sidecar)
        if ids.shape != (len(points),):
            raise ValueError(
                f"{sidecar}: {ids.shape} Gaussian ids do not match the {len(points)} points "
                f"of {os.fspath(path)}"
            )
    else:
        ids = np.full(len(points), -1, np.int64)
    return PointCloud(points, colors.astype(np.float32) / 255.0, ids.astype(np.int64))
