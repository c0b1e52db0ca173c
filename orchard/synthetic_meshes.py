"""Mesh primitives of the synthetic orchard: tubes (wood, stems, posts, wires), leaf blades, apples.

Every builder is vectorised over a batch of instances and returns plain numpy arrays: vertices
[V, 3] float64 (metres), faces [F, 3] int64 (indices into those vertices) and, where the shape
knows better than face averaging, vertex normals [V, 3]. Apples are built in their own local
frame: x is the fruit axis (towards the calyx), the box centre at the origin.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from orchard import synthetic_noise as noise


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def any_perpendicular(v: np.ndarray) -> np.ndarray:
    """[..., 3] unit vectors perpendicular to the unit vectors v [..., 3]."""
    helper = np.where(np.abs(v[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    return normalize(np.cross(v, helper))


def frame_from_axis(axis: np.ndarray, roll: np.ndarray | None = None) -> np.ndarray:
    """Rotations [..., 3, 3] whose first column is `axis` [..., 3] (unit), rolled by `roll` rad."""
    u = any_perpendicular(axis)
    w = np.cross(axis, u)
    if roll is not None:
        c, s = np.cos(roll)[..., None], np.sin(roll)[..., None]
        u, w = c * u + s * w, -s * u + c * w
    return np.stack([axis, u, w], axis=-1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V, 3] float32 of a triangle mesh."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    return normalize(acc).astype(np.float32)


def grid_faces(rows: int, cols: int, closed: bool) -> np.ndarray:
    """Triangles [2 (rows-1) cols', 3] of a rows x cols vertex grid (row-major), cols wrapping."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols if closed else cols - 1), indexing="ij")
    c1 = (c + 1) % cols
    a, b = r * cols + c, r * cols + c1
    d, e = (r + 1) * cols + c, (r + 1) * cols + c1
    tris = np.stack([np.stack([a, b, e], -1), np.stack([a, e, d], -1)], axis=-2)
    return tris.reshape(-1, 3).astype(np.int64)


def tubes(paths: np.ndarray, radii: np.ndarray, sides: int, phase: float = 0.0):
    """Generalised cylinders along polylines.

    Args:
      paths: [B, S, 3] centre lines (S >= 2 points each).
      radii: [B, S] radius at each point (0 gives a pointed tip).
      sides: vertices per ring.
      phase: angle of the first ring vertex (rad), e.g. pi/4 for square posts.
    Returns:
      vertices [B*S*sides, 3], faces [B*2*(S-1)*sides, 3], normals [B*S*sides, 3] (radial).
    """
    paths = np.asarray(paths, dtype=np.float64)
    b, s, _ = paths.shape
    tangent = np.empty_like(paths)
    tangent[:, 0] = paths[:, 1] - paths[:, 0]
    tangent[:, -1] = paths[:, -1] - paths[:, -2]
    if s > 2:
        tangent[:, 1:-1] = paths[:, 2:] - paths[:, :-2]
    tangent = normalize(tangent)
    normal = np.empty_like(paths)
    normal[:, 0] = any_perpendicular(tangent[:, 0])
    for k in range(1, s):  # parallel transport: no twisting of the rings
        n = (
            normal[:, k - 1]
            - np.sum(normal[:, k - 1] * tangent[:, k], -1, keepdims=True) * (tangent[:, k])
        )
        normal[:, k] = np.where(
            np.linalg.norm(n, axis=-1, keepdims=True) > 1e-9,
            normalize(n),
            any_perpendicular(tangent[:, k]),
        )
    binormal = np.cross(tangent, normal)
    angles = phase + 2.0 * np.pi * np.arange(sides) / sides
    ring = (
        np.cos(angles)[None, None, :, None] * normal[:, :, None, :]
        + np.sin(angles)[None, None, :, None] * binormal[:, :, None, :]
    )  # [B, S, sides, 3]
    verts = paths[:, :, None, :] + np.asarray(radii)[:, :, None, None] * ring
    local = grid_faces(s, sides, closed=True)
    offsets = (np.arange(b) * s * sides)[:, None, None]
    faces = (local[None] + offsets).reshape(-1, 3)
    return verts.reshape(-1, 3), faces, ring.reshape(-1, 3).astype(np.float32)


# Leaf blade template: (s along the midrib in [0, 1], w across in units of the half width).
_LEAF_UV = np.array(
    [[0, 0], [0.25, 0], [0.5, 0], [0.75, 0], [1.0, 0]]
    + [[0.25, 0.9], [0.5, 1.0], [0.75, 0.65]]
    + [[0.25, -0.9], [0.5, -1.0], [0.75, -0.65]],
    dtype=np.float64,
)
LEAF_MIDRIB = np.array([1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0], dtype=bool)
_LEAF_FACES = np.array(
    [[0, 1, 5], [1, 6, 5], [1, 2, 6], [2, 7, 6], [2, 3, 7], [3, 4, 7]]
    + [[0, 8, 1], [1, 8, 9], [1, 9, 2], [2, 9, 10], [2, 10, 3], [3, 10, 4]],
    dtype=np.int64,
)


def leaf_blades(base, tip_dir, normal, length, width, fold, curl):
    """Small oriented leaf blades (11 vertices, 12 triangles each), folded along the midrib.

    Args:
      base: [N, 3] blade base points; tip_dir: [N, 3] unit midrib directions; normal: [N, 3]
        unit blade normals (orthogonal to tip_dir); length, width: [N] full length and width (m);
      fold: [N] rise of the edges per unit of half width (V shape); curl: [N] droop of the tip in
        units of the length (negative normal direction).
    Returns:
      vertices [N*11, 3], faces [N*12, 3] (front side towards `normal`).
    """
    side = np.cross(normal, tip_dir)
    s = _LEAF_UV[None, :, 0]
    w = _LEAF_UV[None, :, 1] * (0.5 * width)[:, None]
    lift = fold[:, None] * np.abs(w) - curl[:, None] * s * s * length[:, None]
    verts = (
        base[:, None]
        + tip_dir[:, None] * (s * length[:, None])[..., None]
        + side[:, None] * w[..., None]
        + normal[:, None] * lift[..., None]
    )
    faces = _LEAF_FACES[None] + (np.arange(len(base)) * len(_LEAF_UV))[:, None, None]
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


@dataclasses.dataclass(frozen=True)
class FruitShape:
    """Per-fruit shape parameters, each [M]: the surface of revolution around local x.

    radius: equatorial radius a (m); flatten: polar/equatorial ratio c/a (< 1: flattened);
    calyx_depth, stem_depth: basin depths in units of c; calyx_width, stem_width: basin widths
    (rad of polar angle); cone: widening towards the stem end; lobes: amplitude of the five
    calyx-end ribs; phase: their angle; bump_seed: seed of the small irregularity.
    """

    radius: np.ndarray
    flatten: np.ndarray
    calyx_depth: np.ndarray
    calyx_width: np.ndarray
    stem_depth: np.ndarray
    stem_width: np.ndarray
    cone: np.ndarray
    lobes: np.ndarray
    phase: np.ndarray
    bump_seed: np.ndarray


def fruit_profile(shape: FruitShape, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Surface points [M, K, 3] (local, before centring) at polar angles theta [K] from the calyx
    pole and azimuths phi [K]."""
    a = shape.radius[:, None]
    c = a * shape.flatten[:, None]
    th, ph = theta[None], phi[None]
    x = (
        c * np.cos(th)
        - shape.calyx_depth[:, None] * c * np.exp(-((th / shape.calyx_width[:, None]) ** 2))
        + shape.stem_depth[:, None] * c * np.exp(-(((np.pi - th) / shape.stem_width[:, None]) ** 2))
    )
    ribs = (
        shape.lobes[:, None] * np.cos(5.0 * ph + shape.phase[:, None]) * ((1 + np.cos(th)) / 2) ** 3
    )
    unit = np.stack([np.cos(th), np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph)], -1)
    bumps = np.stack(
        [
            noise.fbm(np.broadcast_to(unit[0], (theta.shape[0], 3)), 1.3, 2, int(sd))
            for sd in shape.bump_seed
        ]
    )
    rho = a * np.sin(th) * (1.0 + shape.cone[:, None] * np.cos(th)) * (1.0 + ribs + 0.02 * bumps)
    return np.stack([x, rho * np.cos(ph), rho * np.sin(ph)], -1)


@dataclasses.dataclass(frozen=True)
class FruitMeshes:
    """Batch of apple meshes in their local frames (box centre at the origin, x = axis).

    body_vertices: [M, Vb, 3]; body_faces: [Fb, 3] (same topology for all); body_normals:
    [M, Vb, 3]; calyx: [M, 3] calyx pole (a body vertex); stem_pole: [M, 3];
    size: [M, 3] full box extents along local x and, for y and z, twice the largest distance
    from the x axis (the box holds the fruit at any roll); sepal_vertices: [M, Vs, 3];
    sepal_faces: [Fs, 3]; sepal_hub: [Vs] bool, the calyx eye vertices.
    """

    body_vertices: np.ndarray
    body_faces: np.ndarray
    body_normals: np.ndarray
    calyx: np.ndarray
    stem_pole: np.ndarray
    size: np.ndarray
    sepal_vertices: np.ndarray
    sepal_faces: np.ndarray
    sepal_hub: np.ndarray


def fruit_meshes(shape: FruitShape, rings: int, sectors: int, rng) -> FruitMeshes:
    """Apple bodies (flattened spheroids with calyx basin and stem cavity) and their sepals.

    rings: latitude rings between the poles (denser near the poles); sectors: vertices per ring.
    rng: numpy Generator for the sepal layout.
    """
    m = shape.radius.shape[0]
    t = np.arange(1, rings + 1) / (rings + 1)
    theta_r = np.pi * (t - 0.5 * np.sin(2 * np.pi * t) / (2 * np.pi))
    phi_r = 2 * np.pi * np.arange(sectors) / sectors
    th, ph = np.meshgrid(theta_r, phi_r, indexing="ij")
    theta = np.concatenate([[0.0], th.ravel(), [np.pi]])
    phi = np.concatenate([[0.0], ph.ravel(), [0.0]])
    verts = fruit_profile(shape, theta, phi)  # [M, 2 + rings*sectors, 3]
    n_ring = rings * sectors
    body = grid_faces(rings, sectors, closed=True) + 1
    ring0 = 1 + np.arange(sectors)
    ringl = 1 + (rings - 1) * sectors + np.arange(sectors)
    cap0 = np.stack([np.zeros(sectors, np.int64), np.roll(ring0, -1), ring0], -1)
    capl = np.stack([np.full(sectors, n_ring + 1), ringl, np.roll(ringl, -1)], -1)
    faces = np.concatenate([cap0, body, capl])
    # Orient outwards (the grid's winding depends on the parametrisation): test on fruit 0.
    tri = verts[0][faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.sum(fn * (tri.mean(1) - verts[0].mean(0)), -1)
    if np.sum(outward < 0) > np.sum(outward > 0):
        faces = faces[:, ::-1].copy()

    # Sepals: a dark hub (the calyx eye) and five pointed blades along the basin wall, lifted a
    # little off the surface so that they cover it.
    n_sep = 5
    phi0 = rng.uniform(0, 2 * np.pi, m)[:, None]
    phis = phi0 + 2 * np.pi * np.arange(n_sep)[None] / n_sep  # [M, 5]
    base_th = 0.09 * np.ones((m, 2 * n_sep))
    base_ph = np.stack([phis - 0.28, phis + 0.28], -1).reshape(m, 2 * n_sep)
    tip_th = shape.calyx_width[:, None] * rng.uniform(0.75, 1.05, (m, n_sep))
    tip_ph = phis + rng.uniform(-0.12, 0.12, (m, n_sep))
    sep_th = np.concatenate([np.zeros((m, 1)), base_th, tip_th], 1)
    sep_ph = np.concatenate([np.zeros((m, 1)), base_ph, tip_ph], 1)
    sep = np.stack(
        [fruit_profile(_take(shape, i), sep_th[i], sep_ph[i])[0] for i in range(m)]
    )  # [M, 16, 3]
    sep[..., 0] += 0.0008
    hub = np.arange(2 * n_sep)
    hub_faces = np.stack([np.zeros(2 * n_sep, np.int64), 1 + hub, 1 + (hub + 1) % (2 * n_sep)], -1)
    k = np.arange(n_sep)
    blade_faces = np.stack([1 + 2 * k, 1 + 2 * k + 1, 1 + 2 * n_sep + k], -1)
    sep_faces = np.concatenate([hub_faces, blade_faces])
    sep_hub = np.zeros(1 + 3 * n_sep, bool)
    sep_hub[0] = True

    # Centre the box of body and sepals on the axis, then scale each fruit so that its widest
    # diameter is exactly 2 * radius (ribs included).
    both = np.concatenate([verts, sep], axis=1)
    shift = -(both[..., 0].max(1) + both[..., 0].min(1)) / 2
    verts[..., 0] += shift[:, None]
    sep[..., 0] += shift[:, None]
    measured = 2 * np.maximum(np.abs(verts[..., 1]).max(1), np.abs(verts[..., 2]).max(1))
    scale = (2 * shape.radius / measured)[:, None, None]
    verts, sep = verts * scale, sep * scale
    both = np.concatenate([verts, sep], axis=1)
    # The box holds the fruit at any roll about its axis (geometry.canonical_boxes): both side
    # sizes are twice the largest distance from the axis.
    side = 2 * np.hypot(both[..., 1], both[..., 2]).max(1)
    size = np.stack([both[..., 0].max(1) - both[..., 0].min(1), side, side], -1)
    nv = verts.shape[1]
    all_faces = (faces[None] + (np.arange(m) * nv)[:, None, None]).reshape(-1, 3)
    normals = vertex_normals(verts.reshape(-1, 3), all_faces).reshape(m, nv, 3)
    return FruitMeshes(
        body_vertices=verts,
        body_faces=faces,
        body_normals=normals,
        calyx=verts[:, 0].copy(),
        stem_pole=verts[:, -1].copy(),
        size=size,
        sepal_vertices=sep,
        sepal_faces=sep_faces,
        sepal_hub=sep_hub,
    )


def _take(shape: FruitShape, i: int) -> FruitShape:
    return FruitShape(
        **{f.name: getattr(shape, f.name)[i : i + 1] for f in dataclasses.fields(shape)}
    )


def point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances [N, M] from points [N, 3] to segments a [M, 3] -> b [M, 3]."""
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab[None], -1) / np.maximum(np.sum(ab * ab, -1), 1e-12)[None], 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)
