"""EWA projection of 3D Gaussians to 2D image-plane Gaussians (gsplat 1.5 semantics).

For one pinhole camera in the OpenCV frame: means go world -> camera with `viewmat`, the 3D
covariance R S S^T R^T goes through the perspective Jacobian (with gsplat's clamp of x/z and
y/z to the frustum widened by 30%), is dilated by `eps2d`, and inverted to a conic. Gaussians
outside [near, far], with degenerate 2D covariances, below 1/255 opacity, or whose
opacity-aware extent misses the image are culled (radii 0).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

ALPHA_THRESHOLD = 1.0 / 255.0
# gsplat's cap (`extend = 3.33f`). It never binds for opacities <= 1, where the opacity-aware
# extent sqrt(2 ln(255 o)) <= 3.329, so the cut-off drops exactly the contributions under 1/255.
MAX_EXTENT_SIGMAS = 3.33


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Projected:
    """2D Gaussians of one camera.

    Attributes:
      means2d: [N, 2] pixel coordinates of the projected centres (pixel centres at +0.5).
      conics: [N, 3] upper triangle (a, b, c) of the inverse 2D covariance.
      depths: [N] camera-frame z of the centres.
      opacities: [N] opacities used for compositing (times the antialiasing compensation).
      extents: [N] cut-off in standard deviations: min(3.33, sqrt(2 ln(255 opacity))), where
        alpha falls to 1/255; a pixel beyond it is not touched by the Gaussian.
      radii: [N, 2] int32 half-widths in pixels of the axis-aligned box around the cut-off
        ellipse; 0 for culled Gaussians.
      valid: [N] bool, radii > 0.
      covars2d: [N, 3] (xx, xy, yy) of the dilated 2D covariance.
    """

    means2d: jax.Array
    conics: jax.Array
    depths: jax.Array
    opacities: jax.Array
    extents: jax.Array
    radii: jax.Array
    valid: jax.Array
    covars2d: jax.Array


def quat_to_rotmat(quats: jax.Array) -> jax.Array:
    """Rotation matrices of (w, x, y, z) quaternions, normalised here. [..., 4] -> [..., 3, 3]."""
    norm = jnp.sqrt(jnp.sum(quats * quats, axis=-1, keepdims=True))
    q = quats / jnp.maximum(norm, 1e-12)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return jnp.stack(rows, axis=-1).reshape(quats.shape[:-1] + (3, 3))


def covariances(quats: jax.Array, scales: jax.Array) -> jax.Array:
    """3D covariances R S S^T R^T. quats: [N, 4] wxyz, scales: [N, 3] std devs -> [N, 3, 3]."""
    m = quat_to_rotmat(quats) * scales[..., None, :]
    return m @ jnp.swapaxes(m, -1, -2)


def project(
    means: jax.Array,
    quats: jax.Array,
    scales: jax.Array,
    opacities: jax.Array,
    viewmat: jax.Array,
    K: jax.Array,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    antialiased: bool = False,
    covars: jax.Array | None = None,
) -> Projected:
    """Projects Gaussians into one camera.

    Args:
      means: [N, 3] world-space centres.
      quats: [N, 4] wxyz rotations (need not be normalised).
      scales: [N, 3] standard deviations along the local axes.
      opacities: [N] in [0, 1].
      viewmat: [4, 4] cam_from_world.
      K: [3, 3] intrinsics.
      width, height: image size in pixels.
      near_plane, far_plane: depth range kept.
      eps2d: dilation added to the 2D covariance diagonal (pixels^2).
      antialiased: scale opacities by sqrt(det(cov2d) / det(cov2d + eps2d I)).
      covars: optional [N, 3, 3] world covariances used instead of quats/scales.

    Returns:
      The `Projected` 2D Gaussians.
    """
    rot = viewmat[:3, :3]
    means_c = means @ rot.T + viewmat[:3, 3]
    if covars is None:
        covars = covariances(quats, scales)
    covars_c = rot @ covars @ rot.T

    x, y, z = means_c[:, 0], means_c[:, 1], means_c[:, 2]
    in_depth = (z > near_plane) & (z < far_plane)
    safe_z = jnp.where(in_depth, z, 1.0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = safe_z * jnp.clip(x / safe_z, -lim_x_neg, lim_x_pos)
    ty = safe_z * jnp.clip(y / safe_z, -lim_y_neg, lim_y_pos)

    zeros = jnp.zeros_like(safe_z)
    jac = jnp.stack(
        [fx / safe_z, zeros, -fx * tx / safe_z**2, zeros, fy / safe_z, -fy * ty / safe_z**2],
        axis=-1,
    ).reshape(-1, 2, 3)
    cov2d = jac @ covars_c @ jnp.swapaxes(jac, -1, -2)
    means2d = jnp.stack([fx * x / safe_z + cx, fy * y / safe_z + cy], axis=-1)

    a, b, c = cov2d[:, 0, 0], 0.5 * (cov2d[:, 0, 1] + cov2d[:, 1, 0]), cov2d[:, 1, 1]
    det_orig = a * c - b * b
    a = a + eps2d
    c = c + eps2d
    det = a * c - b * b
    ok_det = det > 0
    safe_det = jnp.where(ok_det, det, 1.0)
    conics = jnp.stack([c / safe_det, -b / safe_det, a / safe_det], axis=-1)

    if antialiased:
        ratio = det_orig / safe_det
        positive = ratio > 0
        compensation = jnp.where(positive, jnp.sqrt(jnp.where(positive, ratio, 1.0)), 0.0)
        opacities = opacities * compensation

    # Opacity-aware extent (arXiv 2402.00525, B.2): beyond it alpha < 1/255.
    bright = opacities > ALPHA_THRESHOLD
    log_ratio = jnp.log(jnp.where(bright, opacities / ALPHA_THRESHOLD, 2.0))
    extents = jnp.minimum(MAX_EXTENT_SIGMAS, jnp.sqrt(2.0 * log_ratio))
    extents = jax.lax.stop_gradient(extents)
    rx = jnp.ceil(extents * jnp.sqrt(jnp.clip(jax.lax.stop_gradient(a), 0.0, None)))
    ry = jnp.ceil(extents * jnp.sqrt(jnp.clip(jax.lax.stop_gradient(c), 0.0, None)))
    mx, my = jax.lax.stop_gradient(means2d[:, 0]), jax.lax.stop_gradient(means2d[:, 1])
    on_screen = (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
    finite = jnp.all(jnp.isfinite(means2d), axis=-1) & jnp.all(jnp.isfinite(conics), axis=-1)
    valid = in_depth & ok_det & bright & on_screen & finite & ((rx > 0) | (ry > 0))
    radii = jnp.where(valid[:, None], jnp.stack([rx, ry], axis=-1), 0.0).astype(jnp.int32)
    return Projected(
        means2d=means2d,
        conics=conics,
        depths=z,
        opacities=opacities,
        extents=extents,
        radii=radii,
        valid=valid,
        covars2d=jnp.stack([a, b, c], axis=-1),
    )


def surface_terms(means, quats, scales, viewmat, K) -> jax.Array:
    """Per-Gaussian terms of the surface depth (`gsplat_jax.rasterize`): [N, 3] (sigma_z, gx,
    gy).

    With A the inverse camera-frame covariance and d0 = mean_c / z_c its centre's ray
    (z-normalised, so that a distance along it is a depth), sigma_z = (d0^T A d0)^(-1/2) is the
    Gaussian's standard deviation along that ray in depth units, and (gx, gy) the gradient per
    pixel of the depth of the ray's point of highest density, -z_c (A d0)_{x,y} / (d0^T A d0)
    / (fx, fy): zero for a disc facing the camera, a tilted disc's plane otherwise.

    Args:
      means: [N, 3] world centres; quats: [N, 4] wxyz; scales: [N, 3] std devs.
      viewmat: [4, 4] cam_from_world; K: [3, 3].
    """
    rot = viewmat[:3, :3]
    means_c = means @ rot.T + viewmat[:3, 3]
    z = means_c[:, 2]
    safe_z = jnp.where(jnp.abs(z) > 1e-6, z, 1e-6)
    d0 = means_c / safe_z[:, None]
    rc = rot @ quat_to_rotmat(quats)  # [N, 3, 3] local -> camera
    inv_s = 1.0 / jnp.maximum(scales, 1e-8)
    v = jnp.einsum("nji,nj->ni", rc, d0) * inv_s  # S^-1 Rc^T d0
    q = jnp.sum(v * v, axis=-1)
    a_d0 = jnp.einsum("nij,nj->ni", rc, v * inv_s)  # Rc S^-2 Rc^T d0
    sigma_z = jax.lax.rsqrt(q)
    gx = -z * a_d0[:, 0] / (q * K[0, 0])
    gy = -z * a_d0[:, 1] / (q * K[1, 1])
    return jnp.stack([sigma_z, gx, gy], axis=-1)
