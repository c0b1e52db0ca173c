"""Oriented 3D boxes and the fruit axis, for numpy and jax (`xnp`).

Conventions (DESIGN.md): a box is centre [3], size [3] (full extents along the box axes) and
rotation [3, 3] whose columns are the box axes in the frame the box is expressed in; the first
column is the fruit axis (unit vector from the fruit centre towards the calyx). Pitch p and yaw y
of an axis v: v = (cos p cos y, cos p sin y, -sin p); roll is undefined and 0. A fruit box's
roll about its axis is the canonical one of its frame (`canonical_boxes`), for labels and
predictions alike.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Boxes:
    """Oriented boxes. centers: [..., 3]; sizes: [..., 3] full extents; rotations: [..., 3, 3]
    (columns = box axes, first column = fruit axis)."""

    centers: jax.Array
    sizes: jax.Array
    rotations: jax.Array

    @property
    def axes(self):
        """[..., 3] fruit axes (the first rotation column)."""
        return self.rotations[..., :, 0]

    def take(self, index) -> Boxes:
        """The boxes at `index` (an index array or mask over the leading axis)."""
        return Boxes(self.centers[index], self.sizes[index], self.rotations[index])


def _normalize(v, xnp, eps=1e-12):
    n = xnp.sqrt(xnp.sum(v * v, axis=-1, keepdims=True))
    return v / xnp.maximum(n, eps)


def unit(v):
    """v: [..., 3] (jax) -> v / sqrt(|v|^2 + 1e-12): smooth at zero (a zero vector stays zero
    with a finite gradient), for the network's predicted directions; `_normalize` serves the
    labels' exact geometry."""
    return v / jnp.sqrt(jnp.sum(v**2, -1, keepdims=True) + 1e-12)


def rotation_from_axis(axis, xnp=np):
    """Deterministic right-handed rotation whose first column is `axis`.

    axis: [..., 3] (normalised here) -> [..., 3, 3]. The second column is the unit vector
    perpendicular to the axis in the plane of the axis and the helper direction (0, 0, 1), or
    (0, 1, 0) when the axis is within ~8 degrees of (0, 0, +-1); the third is their cross
    product. Any rotation about the axis describes the same fruit; this one is the canonical
    choice used for labels.
    """
    a = _normalize(xnp.asarray(axis), xnp)
    near_pole = xnp.abs(a[..., 2:3]) > 0.99
    helper = xnp.where(
        near_pole, xnp.asarray([0.0, 1.0, 0.0], a.dtype), xnp.asarray([0.0, 0.0, 1.0], a.dtype)
    )
    b = _normalize(helper - xnp.sum(helper * a, axis=-1, keepdims=True) * a, xnp)
    c = xnp.cross(a, b)
    return xnp.stack([a, b, c], axis=-1)


def pitch_yaw_from_axis(axis, xnp=np):
    """axis: [..., 3] -> (pitch [...], yaw [...]) in radians, v = (cos p cos y, cos p sin y,
    -sin p). Yaw is arctan2's, in [-pi, pi] (-pi for a signed-zero -0.0 y); at the poles
    (|v_z| = 1) yaw is 0."""
    a = _normalize(xnp.asarray(axis), xnp)
    pitch = xnp.arcsin(xnp.clip(-a[..., 2], -1.0, 1.0))
    horizontal = xnp.hypot(a[..., 0], a[..., 1]) > 1e-9
    yaw = xnp.where(horizontal, xnp.arctan2(a[..., 1], a[..., 0]), 0.0)
    return pitch, yaw


def axis_from_pitch_yaw(pitch, yaw, xnp=np):
    """(pitch [...], yaw [...]) radians -> unit axis [..., 3]."""
    cp = xnp.cos(pitch)
    return xnp.stack([cp * xnp.cos(yaw), cp * xnp.sin(yaw), -xnp.sin(pitch)], axis=-1)


def angle_between(a, b, xnp=np):
    """Angle in degrees between vectors a [..., 3] and b [..., 3] (NaN-safe, clipped)."""
    cos = xnp.sum(_normalize(a, xnp) * _normalize(b, xnp), axis=-1)
    return xnp.degrees(xnp.arccos(xnp.clip(cos, -1.0, 1.0)))


def wrap_degrees(d, xnp=np):
    """Wraps angle differences in degrees into [-180, 180)."""
    return (d + 180.0) % 360.0 - 180.0


def transform_boxes(boxes: Boxes, frame_from_world, xnp=np) -> Boxes:
    """Expresses boxes (world frame) in another frame. frame_from_world: [4, 4] rigid."""
    rot = frame_from_world[:3, :3]
    return Boxes(
        centers=boxes.centers @ rot.T + frame_from_world[:3, 3],
        sizes=boxes.sizes,
        rotations=xnp.einsum("ij,...jk->...ik", rot, boxes.rotations),
    )


def canonical_boxes(boxes: Boxes, xnp=np) -> Boxes:
    """The fruit boxes with the canonical roll of the frame they are expressed in.

    A fruit is a solid about its axis, so its box's roll about the axis is a free choice, but
    an oriented-box IoU counts it: a box of square cross-section against itself turned 45
    degrees about its axis has an IoU of 0.71. Labels therefore take the roll the network's
    boxes take (`rotation_from_axis` of the axis in the same frame), so that an exact
    prediction has IoU 1 with its label. The cross-section is made square (both side sizes the
    larger of the two), which leaves a box that holds the fruit's widest circle at any roll.

    boxes: centers [..., 3], sizes [..., 3], rotations [..., 3, 3] -> the same fruits' Boxes.
    """
    sizes = xnp.asarray(boxes.sizes)
    side = xnp.maximum(sizes[..., 1], sizes[..., 2])
    return Boxes(
        centers=boxes.centers,
        sizes=xnp.stack([sizes[..., 0], side, side], axis=-1),
        rotations=rotation_from_axis(boxes.axes, xnp=xnp),
    )


def _disk_samples(n: int = 4096) -> np.ndarray:
    """[n, 2] points spread evenly over the unit disk (a sunflower pattern, equal area each)."""
    k = np.arange(n) + 0.5
    r, phi = np.sqrt(k / n), k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def box_truncation(centers, sizes, rotations, K, width: int, height: int) -> np.ndarray:
    """Fraction of each fruit's image lying outside the image: the silhouette of the ellipsoid
    inscribed in its box (semi-axes size / 2 along the box axes) under the pinhole K.

    The silhouette of an ellipsoid is an ellipse: with M = R diag(size / 2)^2 R^T - c c^T the
    dual image conic is C* = K M K^T, and normalised to C*[2, 2] = -1 it reads
    [[E - m m^T, -m], [-m^T, -1]] with m the ellipse's centre and E its shape ((x - m)^T E^-1
    (x - m) <= 1). The fraction is counted on 4,096 points of equal area inside the ellipse
    (within ~0.2%), the image being [0, width] x [0, height] (pixel centres at +0.5).

    centers [L, 3], sizes [L, 3], rotations [L, 3, 3] (camera frame, metres); K [3, 3] ->
    truncation [L] in [0, 1]; 1 for an ellipsoid reaching behind the camera's plane (z <= 0).
    """
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    half = 0.5 * np.asarray(sizes, np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    K = np.asarray(K, np.float64)
    m3 = np.einsum("lij,lj,lkj->lik", rot, half**2, rot) - c[:, :, None] * c[:, None, :]
    dual = np.einsum("ij,ljk,mk->lim", K, m3, K)
    scale = -dual[:, 2, 2]
    in_front = (scale > 0) & (c[:, 2] > 0)
    n = dual / np.where(in_front, scale, 1.0)[:, None, None]
    m = -n[:, :2, 2]
    shape = n[:, :2, :2] + m[:, :, None] * m[:, None, :]
    out = np.ones(len(c))
    ok = in_front & (np.linalg.eigvalsh(shape)[:, 0] > 0) if len(c) else in_front
    if ok.any():
        chol = np.linalg.cholesky(shape[ok])
        pts = m[ok][:, None, :] + np.einsum("lij,nj->lni", chol, _disk_samples())
        inside = (pts[..., 0] >= 0) & (pts[..., 0] <= width) & (pts[..., 1] >= 0)
        inside &= pts[..., 1] <= height
        out[ok] = 1.0 - inside.mean(axis=-1)
    return out


def box_corners(centers, sizes, rotations, xnp=np):
    """The 8 corners of oriented boxes: centers [..., 3], sizes [..., 3], rotations [..., 3, 3]
    -> [..., 8, 3]. Corner c has local coordinates (+-size/2) with the sign of axis k set by
    bit k of c (bit set = +)."""
    signs = np.array([[1.0 if (c >> k) & 1 else -1.0 for k in range(3)] for c in range(8)])
    local = 0.5 * xnp.asarray(signs) * xnp.asarray(sizes)[..., None, :]
    return xnp.asarray(centers)[..., None, :] + xnp.einsum(
        "...ij,...cj->...ci", xnp.asarray(rotations), local
    )


def box_volume(sizes, xnp=np):
    """sizes [..., 3] full extents -> volumes [...]."""
    return xnp.prod(xnp.asarray(sizes), axis=-1)


# Exact 3D IoU of oriented boxes.
#
# The intersection P = A n B of two boxes is convex; its boundary is (dA n B) u (dB n A). Each of
# the 6 faces of A is clipped (Sutherland-Hodgman, in the face's own 2D coordinates) by the 6
# half-spaces of B and vice versa, and the volume follows from the divergence theorem,
# V = 1/3 sum_f h_f area_f, with h_f the signed distance of face f's plane from a common origin
# (the midpoint of the two centres). Clipping a rectangle by 6 half-planes leaves a convex
# polygon of at most 4 + 6 vertices, so everything has a static shape.
#
# Coincident planes (a box against itself, nested boxes sharing a face, boxes shifted along one
# axis) would count a shared face twice or not at all. A tolerance eps breaks the tie: A's faces
# are clipped by B grown by eps, B's faces by A shrunk by eps, so a face shared with the same
# outward normal is counted once (A's copy). Faces of opposite normals that meet (boxes touching)
# are both clipped strictly, so neither counts and the touching volume is 0. The error this
# introduces is O(eps * area).

_FACE_AXIS = (0, 0, 1, 1, 2, 2)  # face f is normal to box axis _FACE_AXIS[f] ...
_FACE_SIGN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)  # ... on its _FACE_SIGN[f] side
_MAX_VERTICES = 10  # a rectangle clipped by 6 half-planes
_EPS_ULPS = 32.0
_CHUNK_PAIRS = 1024  # pairs per step of the all-pairs path (keeps intermediates in cache)
_MIN_CANDIDATES = 256


def _per_face(x, shift=0):
    """x [..., 3] -> [..., 6]: component (_FACE_AXIS[f] + shift) % 3 for each face f (static
    slices rather than fancy indexing, so the trace is the same with and without x64)."""
    return jnp.stack([x[..., (k + shift) % 3] for k in _FACE_AXIS], axis=-1)


def _gather(x, idx):
    """x [..., K, C], idx [..., J] -> [..., J, C]."""
    return jnp.take_along_axis(x, idx[..., None], axis=-2)


def _clip_polygon(poly, count, coef, offset):
    """Clips convex polygons by the half-planes coef . p <= offset (Sutherland-Hodgman).

    poly: [..., K, 2] vertices in order, the first `count` valid; count: [...] int;
    coef: [..., 2]; offset: [...]. Returns (poly [..., K, 2], count [...]). The kept vertices of a
    convex polygon form one cyclic run s..e; the output is the entry point, the run, the exit
    point (or the polygon unchanged when all of it is kept, or nothing).
    """
    k = poly.shape[-2]
    idx = jnp.arange(k)
    n = jnp.maximum(count, 1)[..., None]
    d = jnp.sum(poly * coef[..., None, :], axis=-1) - offset[..., None]
    inside = (d <= 0.0) & (idx < count[..., None])
    n_in = jnp.sum(inside, axis=-1)
    inside_prev = jnp.take_along_axis(inside, (idx - 1) % n, axis=-1)
    s = jnp.argmax(inside & ~inside_prev, axis=-1)[..., None]
    e = (s + n_in[..., None] - 1) % n

    def crossing(i, j):  # point where edge i -> j meets the line; [..., 1] indices
        di, dj = jnp.take_along_axis(d, i, -1), jnp.take_along_axis(d, j, -1)
        denom = di - dj
        t = di / jnp.where(denom == 0.0, 1.0, denom)
        pi, pj = _gather(poly, i), _gather(poly, j)
        return pi + t[..., None] * (pj - pi)

    enter = crossing((s - 1) % n, s)  # [..., 1, 2]
    leave = crossing(e, (e + 1) % n)
    run = _gather(poly, (s + idx - 1) % n)
    m = idx[:, None]
    clipped = jnp.where(m == 0, enter, jnp.where(m == n_in[..., None, None] + 1, leave, run))
    keep_all = (n_in == count)[..., None, None]
    new_count = jnp.where(n_in == count, count, jnp.where(n_in == 0, 0, n_in + 2)).astype(
        count.dtype
    )
    return jnp.where(keep_all, poly, clipped), new_count


def _clipped_face_terms(rel, q, sizes_x, sizes_y, tol):
    """sum_f h_f area_f over the 6 faces of boxes X clipped by boxes Y, in Y's frame.

    rel: [..., 3] centre of X minus centre of Y, in Y's frame; q: [..., 3, 3] rotation of X in
    Y's frame; sizes_x, sizes_y: [..., 3]; tol: [...] signed tolerance for faces that are not
    opposite to the clipping plane (+eps grows Y, -eps shrinks it). Returns [...].
    """
    sign = jnp.asarray(_FACE_SIGN, q.dtype)
    normals = jnp.moveaxis(_per_face(q), -1, -2) * sign[:, None]  # [..., 6, 3]
    u = jnp.moveaxis(_per_face(q, 1), -1, -2)  # [..., 6, 3] in-face axes
    v = jnp.moveaxis(_per_face(q, 2), -1, -2)
    half_x = 0.5 * sizes_x
    centers = rel[..., None, :] + normals * _per_face(half_x)[..., None]  # [..., 6, 3]
    a, b = _per_face(half_x, 1), _per_face(half_x, 2)  # [..., 6] half extents along u, v
    corners = jnp.stack(
        [jnp.stack([-a, -b], -1), jnp.stack([a, -b], -1), jnp.stack([a, b], -1)]
        + [jnp.stack([-a, b], -1)],
        axis=-2,
    )  # [..., 6, 4, 2], counter-clockwise
    pad = jnp.zeros(corners.shape[:-2] + (_MAX_VERTICES - 4, 2), corners.dtype)
    poly = jnp.concatenate([corners, pad], axis=-2)
    count = jnp.full(corners.shape[:-2], 4, jnp.int32)
    # Y's 6 half-spaces tau * p_m <= size_m / 2 (plane axis m, side tau) on the faces
    # p = centre + x u + y v, as 2D half-planes coef . (x, y) <= offset: [6 planes, ..., 6].
    coefs, offsets = [], []
    for m, tau in zip(_FACE_AXIS, _FACE_SIGN, strict=True):
        face_tol = jnp.where(tau * normals[..., m] < -0.5, -jnp.abs(tol)[..., None], tol[..., None])
        coefs.append(tau * jnp.stack([u[..., m], v[..., m]], axis=-1))
        offsets.append(0.5 * sizes_y[..., m, None] + face_tol - tau * centers[..., m])

    def clip(carry, plane):
        return _clip_polygon(*carry, *plane), None

    (poly, count), _ = jax.lax.scan(clip, (poly, count), (jnp.stack(coefs), jnp.stack(offsets)))
    p0 = poly[..., :1, :]
    e1, e2 = poly[..., 1:-1, :] - p0, poly[..., 2:, :] - p0
    fan = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    fan_valid = jnp.arange(1, _MAX_VERTICES - 1) < (count[..., None] - 1)
    area = 0.5 * jnp.abs(jnp.sum(jnp.where(fan_valid, fan, 0.0), axis=-1))  # [..., 6]
    # Signed distance of each face plane from the midpoint of the two centres.
    h = _per_face(half_x) + 0.5 * jnp.sum(normals * rel[..., None, :], axis=-1)
    return jnp.sum(h * area, axis=-1)


def _as_float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _paired_intersection(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b):
    """Intersection volumes of box pairs with broadcast leading dims [...] -> [...]."""
    ca, sa, ra = _as_float(centers_a), _as_float(sizes_a), _as_float(rotations_a)
    cb, sb, rb = _as_float(centers_b), _as_float(sizes_b), _as_float(rotations_b)
    delta = ca - cb
    scale = jnp.max(jnp.abs(delta), -1) + jnp.max(sa, -1) + jnp.max(sb, -1)
    eps = _EPS_ULPS * jnp.finfo(delta.dtype).eps * scale
    rel_a = jnp.einsum("...ji,...j->...i", rb, delta)  # A's centre in B's frame
    rel_b = jnp.einsum("...ji,...j->...i", ra, -delta)
    q_a = jnp.einsum("...ji,...jk->...ik", rb, ra)  # A's rotation in B's frame
    q_b = jnp.swapaxes(q_a, -1, -2)
    sa, sb = jnp.broadcast_arrays(sa, sb)
    # A's faces clipped by B (grown by eps) and B's by A (shrunk), stacked: one kernel.
    terms = _clipped_face_terms(
        jnp.stack([rel_a, rel_b]),
        jnp.stack([q_a, q_b]),
        jnp.stack([sa, sb]),
        jnp.stack([sb, sa]),
        jnp.stack(jnp.broadcast_arrays(eps, -eps)),
    ).sum(axis=0)
    volume = terms / 3.0
    return jnp.clip(volume, 0.0, jnp.minimum(box_volume(sa, jnp), box_volume(sb, jnp)))


def _paired_iou(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b):
    inter = _paired_intersection(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b)
    union = box_volume(_as_float(sizes_a), jnp) + box_volume(_as_float(sizes_b), jnp) - inter
    return jnp.where(union > 0.0, inter / jnp.where(union > 0.0, union, 1.0), 0.0)


@jax.jit
def paired_iou_3d(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b):
    """Exact IoU of box pairs: centers [..., 3], sizes [..., 3] full extents, rotations
    [..., 3, 3] (columns = box axes) for A and B, leading dims broadcast -> [...]."""
    return _paired_iou(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b)


def _bounding_radius(sizes):
    return 0.5 * jnp.sqrt(jnp.sum(sizes * sizes, axis=-1))


def _all_pairs(paired_fn, boxes_a, boxes_b, candidates):
    """paired_fn over all [..., N, M] pairs (leading batch dims shared by A and B). Pairs whose
    bounding spheres are apart are 0 for both the intersection and the IoU; when at most
    `candidates` pairs of the whole batch are near, only those are evaluated (gathered to a
    static [candidates] batch), else every pair is, in chunks."""
    ca, sa, ra = (_as_float(x) for x in boxes_a)
    cb, sb, rb = (_as_float(x) for x in boxes_b)
    batch, n, m = ca.shape[:-2], ca.shape[-2], cb.shape[-2]
    if cb.shape[:-2] != batch:
        raise ValueError(f"iou_3d: batch dims of A {ca.shape[:-2]} and B {cb.shape[:-2]} differ")
    total = math.prod(batch) * n * m
    if total == 0:
        return jnp.zeros(batch + (n, m), ca.dtype)
    ca, sa, ra = ca.reshape(-1, n, 3), sa.reshape(-1, n, 3), ra.reshape(-1, n, 3, 3)
    cb, sb, rb = cb.reshape(-1, m, 3), sb.reshape(-1, m, 3), rb.reshape(-1, m, 3, 3)
    dist = jnp.sqrt(jnp.sum((ca[:, :, None] - cb[:, None]) ** 2, axis=-1))
    reach = _bounding_radius(sa)[:, :, None] + _bounding_radius(sb)[:, None]
    near = (dist <= reach).reshape(-1)

    def evaluate(flat):  # flat pair indices [P] -> [P]
        k, i, j = flat // (n * m), (flat // m) % n, flat % m
        values = jax.lax.map(
            lambda t: paired_fn(*t),
            (ca[k, i], sa[k, i], ra[k, i], cb[k, j], sb[k, j], rb[k, j]),
            batch_size=min(_CHUNK_PAIRS, flat.shape[0]),
        )
        return jnp.where(near[flat], values, 0.0)

    def dense():
        return evaluate(jnp.arange(total))

    def sparse():
        (flat,) = jnp.nonzero(near, size=capacity, fill_value=total)
        values = evaluate(jnp.minimum(flat, total - 1))
        return jnp.zeros(total, values.dtype).at[flat].set(values, mode="drop")

    capacity = max(_MIN_CANDIDATES, total // 8) if candidates is None else candidates
    if capacity >= total:
        return dense().reshape(batch + (n, m))
    return jax.lax.cond(jnp.sum(near) <= capacity, sparse, dense).reshape(batch + (n, m))


@functools.partial(jax.jit, static_argnames="candidates")
def intersection_volume(
    centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b, candidates=None
):
    """Exact intersection volumes of oriented boxes, all pairs (see `iou_3d`). Returns
    [..., N, M] (m^3)."""
    return _all_pairs(
        _paired_intersection,
        (centers_a, sizes_a, rotations_a),
        (centers_b, sizes_b, rotations_b),
        candidates,
    )


@functools.partial(jax.jit, static_argnames="candidates")
def iou_3d(centers_a, sizes_a, rotations_a, centers_b, sizes_b, rotations_b, candidates=None):
    """Exact 3D IoU of oriented boxes, all pairs (jit-compiled; numpy or jax inputs).

    centers_a: [..., N, 3], sizes_a: [..., N, 3] full extents along the rotation's columns,
    rotations_a: [..., N, 3, 3] (columns = box axes); centers_b, sizes_b, rotations_b: the same
    for M boxes, with the same leading batch dims (e.g. one set of boxes per image).
    candidates: static capacity of the sparse path: when at most this many pairs (of the whole
    batch) have overlapping bounding spheres only those are clipped (default
    max(256, pairs // 8)); more falls back to all pairs, so the result is exact either way.
    Under jax.vmap the fallback's lax.cond runs both paths: pass the batch as leading dims
    instead of vmapping. Returns [..., N, M] intersection / union volume (0 where the union is
    empty), accurate to about 32 ulps of the pair's scale (float32 by default, float64 under
    `jax.enable_x64`).
    """
    return _all_pairs(
        _paired_iou,
        (centers_a, sizes_a, rotations_a),
        (centers_b, sizes_b, rotations_b),
        candidates,
    )
