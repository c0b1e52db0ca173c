"""A near-perfect splat of the synthetic orchard: flat Gaussians laid on its meshes.

For tests, and for building labels without training a splat. `mesh_to_gaussians` samples the
surfaces of a World (synthetic_world) at a spacing that grows with the distance from the row
(so that the Gaussians keep a roughly constant size in the photos), and gives each sample a flat
Gaussian in the plane of its face: two in-plane std devs `scale_factor` x the local spacing, the
third `thin_ratio` of that, opacity `opacity`. Its colour is the exact shaded colour the ray
caster (synthetic_render.Renderer.shade: albedo, sun with shadow rays, sky ambient) gives when the
point is seen along its normal, with the texture pre-filtered at the Gaussian's size. Leaves are
two-sided: their SH degree-1 term makes the colour switch from the front-side to the back-side
shade as the view crosses the leaf plane (colour(d) = A + B (d . n)). A dome of Gaussians
carries the sky. Sampling: candidates drawn uniformly on the (adaptively subdivided) triangles at
`oversample` per spacing^2, then thinned to one per voxel of the local spacing.

Measured (smoke orchard, defaults, 2 shared CPU cores): 148k Gaussians (5.4k of them sky) in
~12 s; its render of photo 0 (240 x 160, antialiased) has PSNR 22.7 dB on surface pixels and
14.5 dB on all pixels (object borders bleed ~1 px into the sky), expected depth within 1.7 cm
(median) on posts, ~5 cm on foliage.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from gsplat_jax import gaussians as gaussians_lib
from gsplat_jax import sh as sh_lib
from orchard import synthetic_meshes as meshes
from orchard import synthetic_render as sr
from orchard import synthetic_shading as shading
from orchard import synthetic_world as sw

_FINE = (sw.FRUIT, sw.SEPAL, sw.STEM)  # materials sampled at fruit_spacing_m


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotations -> [N, 4] unit wxyz quaternions (Shepperd's method)."""
    r = np.asarray(rot, np.float64)
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack(
        [
            np.stack([1 + tr, r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0],
                      r[:, 1, 0] - r[:, 0, 1]], -1),
            np.stack([r[:, 2, 1] - r[:, 1, 2], 1 + m00 - m11 - m22, r[:, 0, 1] + r[:, 1, 0],
                      r[:, 0, 2] + r[:, 2, 0]], -1),
            np.stack([r[:, 0, 2] - r[:, 2, 0], r[:, 0, 1] + r[:, 1, 0], 1 - m00 + m11 - m22,
                      r[:, 1, 2] + r[:, 2, 1]], -1),
            np.stack([r[:, 1, 0] - r[:, 0, 1], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1],
                      1 - m00 - m11 + m22], -1),
        ],
        1,
    )  # fmt: skip
    pick = np.argmax(np.stack([tr, m00, m11, m22], -1), -1)
    q = cand[np.arange(len(r)), pick]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def focus_box(world: sw.World) -> tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) axis-aligned box of the row's tree boxes (all non-ground geometry when
    the world has no trees): where the spacing is finest."""
    tr = world.trees
    if len(tr.box_center):
        corners = np.concatenate(
            [tr.box_center - tr.box_size / 2, tr.box_center + tr.box_size / 2]
        )  # tree boxes are axis-aligned in the generator
        return corners.min(0), corners.max(0)
    used = world.faces[world.face_material != sw.GROUND].ravel()
    v = world.vertices[used] if len(used) else world.vertices
    return v.min(0), v.max(0)


def object_widths(world: sw.World) -> np.ndarray:
    """[O] width of each connected piece (World.face_object): its area over its length (the
    diagonal of its bounding box): a leaf's mean width, a tube's circumference."""
    tri = world.vertices[world.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    n = int(world.face_object.max()) + 1 if len(world.face_object) else 0
    obj_area = np.bincount(world.face_object, area, minlength=n)
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, world.face_object, tri.min(1))
    np.maximum.at(hi, world.face_object, tri.max(1))
    return obj_area / np.maximum(np.linalg.norm(hi - lo, axis=-1), 1e-9)


def _box_distance(points, lo, hi):
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=-1)


def _subdivide(tri, bary, face, spacing_fn, base):
    """Splits triangles (4-way, at edge midpoints) until each is small against its local
    spacing (longest edge <= 8 s) and against its distance to the focus (<= 0.5 d, unless
    already <= 8 base). tri [T, 3, 3] world corners; bary [T, 3, 2] their (u, v) in the
    original face; face [T] original face."""
    done = [], [], []
    while len(tri):
        c = tri.mean(1)
        s, d = spacing_fn(c, face)
        edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(1)
        split = (edge > 8 * s) | ((edge > 0.5 * d) & (edge > 8 * base[face]))
        for out, a in zip(done, (tri, bary, face), strict=True):
            out.append(a[~split])
        tri, bary, face = tri[split], bary[split], face[split]
        if not len(tri):
            break

        def four(x):
            m01, m12, m20 = (
                (x[:, 0] + x[:, 1]) / 2,
                (x[:, 1] + x[:, 2]) / 2,
                (x[:, 2] + x[:, 0]) / 2,
            )
            corners = (
                (x[:, 0], m01, m20),
                (m01, x[:, 1], m12),
                (m20, m12, x[:, 2]),
                (m01, m12, m20),
            )
            return np.concatenate([np.stack(t, 1) for t in corners])

        tri, bary, face = four(tri), four(bary), np.tile(face, 4)
    return tuple(np.concatenate(x) for x in done)


def mesh_to_gaussians(
    world: sw.World,
    render_config,
    *,
    spacing_m: float = 0.02,
    fruit_spacing_m: float = 0.005,
    falloff_m: float = 2.0,
    growth: float = 1.5,
    max_gaussians: int = 300_000,
    feature_fraction: float = 1.0,
    oversample: float = 4.0,
    scale_factor: float = 0.7,
    thin_ratio: float = 0.1,
    opacity: float = 0.98,
    sky_spacing_deg: float | None = 2.0,
    seed: int = 0,
    return_faces: bool = False,
):
    """Flat Gaussians on the World's surfaces (module docstring), SH degree 1.

    Args:
      world: the orchard (synthetic_world.World).
      render_config: config.render of the orchard (the shading of the photos).
      spacing_m: sample spacing in the focus box (the row's tree boxes); fruit_spacing_m: on
        fruit, sepals and stems. Away from the box both grow as (1 + d / falloff_m)^growth.
      feature_fraction: the spacing is at most this fraction of the width of the sample's
        object (`object_widths`: thin leaves, twigs and wires get finer samples, not blobs).
      max_gaussians: if the surface samples exceed it, every spacing is scaled up to fit.
      oversample: candidates per spacing^2 before the voxel thinning.
      scale_factor: in-plane std dev / spacing; thin_ratio: normal std dev / in-plane std dev.
      opacity: of every Gaussian.
      sky_spacing_deg: angular spacing of the sky dome (None: no sky).
      seed: sampling seed.
      return_faces: also return face [N] int: the World face under each Gaussian (-1: sky).

    Returns:
      Gaussians [N] (all alive), or (Gaussians, face) with return_faces.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    renderer = sr.Renderer(world, render_config)
    tri = world.vertices[world.faces]
    fine = np.isin(world.face_material, _FINE)
    feature = object_widths(world)[world.face_object]
    lo, hi = focus_box(world)
    for _ in range(4):
        base = np.where(fine, fruit_spacing_m, spacing_m)
        cap = feature_fraction * feature

        def spacing_fn(points, face, base=base, cap=cap):
            d = _box_distance(points, lo, hi)
            return np.minimum(base[face] * (1.0 + d / falloff_m) ** growth, cap[face]), d

        sub_tri, sub_bary, sub_face = _subdivide(
            tri, np.tile(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (len(tri), 1, 1)),
            np.arange(len(tri)), spacing_fn, np.minimum(base, cap),
        )  # fmt: skip
        s_sub = spacing_fn(sub_tri.mean(1), sub_face)[0]
        area = 0.5 * np.linalg.norm(
            np.cross(sub_tri[:, 1] - sub_tri[:, 0], sub_tri[:, 2] - sub_tri[:, 0]), axis=-1
        )
        expected = float(np.sum(area / s_sub**2))
        if expected <= max_gaussians:
            break
        scale = np.sqrt(expected / max_gaussians) * 1.02
        spacing_m, fruit_spacing_m = spacing_m * scale, fruit_spacing_m * scale
        feature_fraction *= scale

    # Candidates, uniform on each sub-triangle.
    share = oversample * area / s_sub**2
    counts = np.floor(share).astype(np.int64) + (rng.random(len(share)) < share % 1.0)
    which = np.repeat(np.arange(len(counts)), counts)
    r1, r2 = rng.random(len(which)), rng.random(len(which))
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    b = sub_bary[which]
    uv = b[:, 0] + r1[:, None] * (b[:, 1] - b[:, 0]) + r2[:, None] * (b[:, 2] - b[:, 0])
    face = sub_face[which]
    s = s_sub[which]

    # Thinning: one candidate per voxel, per spacing level (levels a factor sqrt(2) apart).
    s_min = min(fruit_spacing_m, spacing_m)
    level = np.round(np.log(s / s_min) / np.log(np.sqrt(2.0))).astype(np.int64)
    s_level = s_min * np.sqrt(2.0) ** level
    t = tri[face]
    points = (1 - uv.sum(1, keepdims=True)) * t[:, 0] + uv[:, :1] * t[:, 1] + uv[:, 1:] * t[:, 2]
    order = rng.permutation(len(points))
    keys = np.concatenate([level[:, None], np.floor(points / s_level[:, None]).astype(np.int64)], 1)
    _, first = np.unique(keys[order], axis=0, return_index=True)
    keep = np.sort(order[first])
    points, face, uv, s = points[keep], face[keep], uv[keep], s_level[keep]

    # Orientation: face normal, flipped to the side of the shading normals (outwards).
    ft = tri[face]
    n = meshes.normalize(np.cross(ft[:, 1] - ft[:, 0], ft[:, 2] - ft[:, 0]))
    vn = world.normals[world.faces[face]]
    shade_n = (
        (1 - uv.sum(1, keepdims=True)) * vn[:, 0] + uv[:, :1] * vn[:, 1] + uv[:, 1:] * vn[:, 2]
    )
    n = n * np.where(np.sum(n * shade_n, -1) < 0, -1.0, 1.0)[:, None]
    t1 = meshes.normalize(ft[:, 1] - ft[:, 0])
    t1 = meshes.normalize(t1 - np.sum(t1 * n, -1, keepdims=True) * n)
    rot = np.stack([t1, np.cross(n, t1), n], -1)

    # Colours: the ray caster's shade seen along -n (front), and +n for the back of leaves.
    front = _shade(renderer, points, n, s, face, uv)
    leaf = world.face_material[face] == sw.LEAF
    back = front.copy()
    if np.any(leaf):
        back[leaf] = _shade(renderer, points[leaf], -n[leaf], s[leaf], face[leaf], uv[leaf])
    mean, half = (front + back) / 2, (back - front) / 2  # colour(d) = mean + half (d . n)
    sh = np.zeros((len(points), 4, 3), np.float32)
    sh[:, 0] = sh_lib.rgb_to_sh0(mean)
    c1 = sh_lib.C1
    sh[:, 1] = -half * n[:, 1:2] / c1  # basis -C1 y
    sh[:, 2] = half * n[:, 2:3] / c1  # basis C1 z
    sh[:, 3] = -half * n[:, 0:1] / c1  # basis -C1 x
    in_plane = scale_factor * s
    scales = np.stack([in_plane, in_plane, thin_ratio * in_plane], -1)
    quats = rotmat_to_quat(rot)
    faces_out = face.astype(np.int64)

    if sky_spacing_deg is not None:
        sky = _sky_dome(world, lo, hi, sky_spacing_deg, scale_factor)
        points = np.concatenate([points, sky[0]])
        quats = np.concatenate([quats, sky[1]])
        scales = np.concatenate([scales, sky[2]])
        sh = np.concatenate([sh, sky[3]])
        faces_out = np.concatenate([faces_out, np.full(len(sky[0]), -1)])
    g = gaussians_lib.from_activated(points, quats, scales, np.full(len(points), opacity), sh)
    logging.info(
        "mesh_splat: %d Gaussians (%d surface, spacing %.4f m, fruit %.4f m) in %.1f s",
        len(points), len(keep), spacing_m, fruit_spacing_m, time.perf_counter() - t0,
    )  # fmt: skip
    return (g, faces_out) if return_faces else g


def _shade(renderer: sr.Renderer, points, normal, spacing, face, uv):
    """[N, 3] shade of surface points seen along -normal, texture pre-filtered at `spacing`."""
    dirs = -normal
    origins = points - spacing[:, None] * dirs
    t = spacing.astype(np.float32)
    rgb = renderer.shade(origins, dirs, face.astype(np.int32), t, uv[:, 0], uv[:, 1], 1.0)
    return np.clip(rgb, 0.0, 1.0)


def _sky_dome(world, lo, hi, spacing_deg, scale_factor):
    """Sky Gaussians on a sphere around the scene (directions above -3 degrees), coloured by
    synthetic_shading.sky_color: (means, quats, scales, sh [n, 4, 3])."""
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    radius = 1.2 * np.linalg.norm(world.vertices - centre, axis=-1).max()
    step = np.deg2rad(spacing_deg)
    n_sphere = int(np.ceil(4 * np.pi / step**2))
    k = np.arange(n_sphere) + 0.5
    z = 1 - 2 * k / n_sphere
    phi = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    dirs = dirs[dirs[:, 2] > -np.sin(np.deg2rad(3.0))]
    rgb = shading.sky_color(dirs, world.seed + 5)
    t1 = meshes.normalize(np.cross(dirs, [0.0, 0.0, 1.0]) + [1e-9, 0, 0])
    rot = np.stack([t1, np.cross(-dirs, t1), -dirs], -1)
    size = scale_factor * step * radius
    scales = np.tile([size, size, 0.1 * size], (len(dirs), 1))
    sh = np.zeros((len(dirs), 4, 3), np.float32)
    sh[:, 0] = sh_lib.rgb_to_sh0(rgb)
    return centre + radius * dirs, rotmat_to_quat(rot), scales, sh
