"""Tests of freshnet_jax.geometry: axis <-> pitch/yaw, box corners, and the exact 3D IoU against
closed forms and a slow convex-hull reference (scipy HalfspaceIntersection + ConvexHull)."""

import jax
import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from freshnet_jax import geometry

OCTAGON = 2.0 * (np.sqrt(2.0) - 1.0)  # unit square n the same square rotated by 45 degrees


def rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def iou1(ca, sa, ra, cb, sb, rb, **kw):
    """IoU of one pair of boxes given as [3], [3], [3, 3]."""
    out = geometry.iou_3d(
        np.asarray(ca, float)[None],
        np.asarray(sa, float)[None],
        np.asarray(ra, float)[None],
        np.asarray(cb, float)[None],
        np.asarray(sb, float)[None],
        np.asarray(rb, float)[None],
        **kw,
    )
    return float(out[0, 0])


def _halfspaces(c, s, r):
    normals = np.concatenate([r.T, -r.T])
    offsets = np.concatenate([r.T @ c + s / 2, -(r.T @ c) + s / 2])
    return np.concatenate([normals, -offsets[:, None]], axis=1)  # n . x - o <= 0


def reference_intersection(ca, sa, ra, cb, sb, rb):
    """Slow, obviously-right volume of the intersection: the 12 half-spaces, a Chebyshev centre
    by linear programming, their vertices (HalfspaceIntersection) and the hull's volume."""
    h = np.concatenate([_halfspaces(ca, sa, ra), _halfspaces(cb, sb, rb)])
    a, b = h[:, :3], -h[:, 3]
    res = linprog(
        [0, 0, 0, -1],
        A_ub=np.c_[a, np.linalg.norm(a, axis=1)],
        b_ub=b,
        bounds=[(None, None)] * 3 + [(0, None)],
    )
    if not res.success or res.x[3] < 1e-9:
        return 0.0
    return ConvexHull(HalfspaceIntersection(h, res.x[:3]).intersections).volume


def random_pairs(n, seed):
    """Random box pairs: heavily overlapping, partly overlapping, mostly disjoint, and nested."""
    rng = np.random.default_rng(seed)
    ca = rng.normal(size=(n, 3)) * 0.5
    spread = rng.choice([0.05, 0.3, 1.0], size=(n, 1))
    cb = ca + rng.normal(size=(n, 3)) * spread
    sa = rng.uniform(0.2, 1.5, (n, 3))
    sb = rng.uniform(0.2, 1.5, (n, 3))
    ra = Rotation.random(n, random_state=seed).as_matrix()
    rb = Rotation.random(n, random_state=seed + 1).as_matrix()
    # The last quarter: B nested inside A (small, near A's centre, any orientation).
    k = n // 4
    sa[-k:] = rng.uniform(1.0, 1.5, (k, 3))
    sb[-k:] = rng.uniform(0.1, 0.3, (k, 3))
    cb[-k:] = ca[-k:] + rng.uniform(-0.1, 0.1, (k, 3))
    return ca, sa, ra, cb, sb, rb


def test_pitch_yaw_round_trip():
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    pitch, yaw = geometry.pitch_yaw_from_axis(axis)
    np.testing.assert_allclose(geometry.axis_from_pitch_yaw(pitch, yaw), axis, atol=1e-12)
    rot = geometry.rotation_from_axis(axis)
    np.testing.assert_allclose(rot[..., 0], axis, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    wrapped = geometry.wrap_degrees(np.array([179.0, 181.0, -181.0]))
    np.testing.assert_allclose(wrapped, [179.0, -179.0, 179.0])


def test_box_corners():
    rot = rot_z(0.3)
    corners = geometry.box_corners(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]), rot)
    assert corners.shape == (8, 3)
    local = (corners - [1.0, 2.0, 3.0]) @ rot  # back into the box frame
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    np.testing.assert_allclose(local, np.where(bits, 1.0, -1.0) * [1.0, 2.0, 3.0], atol=1e-12)
    box = geometry.box_corners(np.zeros((2, 3)), np.ones((2, 3)), np.eye(3)[None].repeat(2, 0))
    assert box.shape == (2, 8, 3)


@pytest.mark.parametrize("x64", [False, True])
def test_iou_closed_forms(x64):
    eye, one, zero = np.eye(3), np.ones(3), np.zeros(3)
    tol = 1e-12 if x64 else 2e-5
    cases = [
        ((zero, one, eye, zero, one, eye), 1.0),  # identical
        ((zero, one, rot_z(0.7), zero, one, rot_z(0.7)), 1.0),  # identical, rotated
        ((zero, one, eye, [0.5, 0, 0], one, eye), 0.5 / 1.5),  # shifted along x
        ((zero, one, eye, [0.5, 0.5, 0], one, eye), 0.25 / 1.75),  # shifted along x and y
        ((zero, one, eye, [0.5, 0.5, 0.5], one, eye), 0.125 / 1.875),
        ((zero, 2 * one, eye, [0.5, 0.5, 0.5], one, eye), 1 / 8),  # nested, 3 shared faces
        ((zero, 2 * one, eye, [0.5, 0, 0], one, eye), 1 / 8),  # nested, 1 shared face
        ((zero, 2 * one, eye, [0.1, -0.2, 0.3], one, rot_z(0.3)), 1 / 8),  # strictly nested
        ((zero, one, eye, zero, one, rot_z(np.pi / 4)), OCTAGON / (2 - OCTAGON)),
        ((zero, one, eye, [3, 0, 0], one, eye), 0.0),  # disjoint
        ((zero, one, eye, [1, 0, 0], one, eye), 0.0),  # touching faces
        ((zero, one, eye, [1, 1, 0], one, eye), 0.0),  # touching edges
        ((zero, one, eye, [1, 1, 1], one, eye), 0.0),  # touching corners
        ((zero, [1, 1, 1], eye, zero, [1, 1, 2], eye), 0.5),  # sizes count
        ((zero, [1, 2, 3], eye, zero, [3, 2, 1], eye), 2 / (12 - 2)),
    ]
    with jax.enable_x64(x64):
        for args, expected in cases:
            assert iou1(*args) == pytest.approx(expected, abs=tol), (args, expected)


def test_rotated_octagon_intersection_volume():
    with jax.enable_x64(True):
        r = rot_z(np.pi / 4)[None]
        v = geometry.intersection_volume(
            np.zeros((1, 3)), np.ones((1, 3)), np.eye(3)[None], np.zeros((1, 3)), np.ones((1, 3)), r
        )
        assert float(v[0, 0]) == pytest.approx(OCTAGON, rel=1e-12)  # height 1


def test_iou_matches_convex_hull_reference():
    ca, sa, ra, cb, sb, rb = random_pairs(120, seed=3)
    pairs = zip(ca, sa, ra, cb, sb, rb, strict=True)
    expected = np.array([reference_intersection(*p) for p in pairs])
    assert (expected == 0).sum() >= 10 and (expected > 0).sum() >= 60  # all kinds present
    with jax.enable_x64(True):
        iou = np.asarray(geometry.paired_iou_3d(ca, sa, ra, cb, sb, rb))
    inter = iou * (sa.prod(-1) + sb.prod(-1)) / (1.0 + iou)
    np.testing.assert_allclose(inter, expected, rtol=1e-9, atol=1e-12)
    union = sa.prod(-1) + sb.prod(-1) - expected
    # float32 (the default) is accurate to a few 1e-6 of the boxes' scale.
    iou32 = np.asarray(geometry.paired_iou_3d(ca, sa, ra, cb, sb, rb))
    np.testing.assert_allclose(iou32, expected / union, atol=2e-5)


def test_iou_invariant_under_rigid_motion():
    ca, sa, ra, cb, sb, rb = random_pairs(40, seed=5)
    rng = np.random.default_rng(1)
    rot = Rotation.random(random_state=7).as_matrix()
    shift = rng.normal(size=3) * 2.0
    with jax.enable_x64(True):
        before = geometry.paired_iou_3d(ca, sa, ra, cb, sb, rb)
        after = geometry.paired_iou_3d(
            ca @ rot.T + shift, sa, rot @ ra, cb @ rot.T + shift, sb, rot @ rb
        )
        # The box axes may point either way along each rotation column (a flipped pair of
        # columns is the same box).
        flip = np.diag([-1.0, -1.0, 1.0])
        flipped = geometry.paired_iou_3d(ca, sa, ra @ flip, cb, sb, rb)
    np.testing.assert_allclose(after, before, atol=1e-12)
    np.testing.assert_allclose(flipped, before, atol=1e-12)


def test_iou_all_pairs_sparse_path_and_fallback():
    """Few near pairs take the sparse path, many the all-pairs fallback; both are exact."""
    rng = np.random.default_rng(2)
    n = 40
    r = Rotation.random(n, random_state=3).as_matrix()
    s = rng.uniform(0.06, 0.09, (n, 3))
    spread_out = np.repeat(rng.uniform(-0.3, 0.3, (8, 3)), 5, axis=0) + rng.normal(0, 0.01, (n, 3))
    clustered = rng.normal(0, 0.01, (n, 3))
    for c, near_pairs in ((spread_out, (100, 256)), (clustered, (256, n * n))):
        out = np.asarray(geometry.iou_3d(c, s, r, c, s, r))  # default capacity: 256 pairs
        reference = np.asarray(
            geometry.paired_iou_3d(c[:, None], s[:, None], r[:, None], c[None], s[None], r[None])
        )
        assert out.shape == (n, n)
        assert near_pairs[0] < (reference > 0).sum() <= near_pairs[1]
        np.testing.assert_allclose(out, reference, atol=1e-6)
        np.testing.assert_allclose(out, out.T, atol=2e-5)
        np.testing.assert_allclose(np.diag(out), 1.0, atol=2e-5)
    assert geometry.iou_3d(c[:0], s[:0], r[:0], c, s, r).shape == (0, n)


def test_iou_batch_dims():
    """Leading batch dims (one box set per image): the sparse path over the whole batch."""
    rng = np.random.default_rng(2)
    n = 40
    r = Rotation.random(n, random_state=3).as_matrix()
    s = rng.uniform(0.06, 0.09, (n, 3))
    spread_out = np.repeat(rng.uniform(-0.3, 0.3, (8, 3)), 5, axis=0) + rng.normal(0, 0.01, (n, 3))
    images = np.stack([spread_out, spread_out[::-1] + 0.01])
    sb, rb = np.stack([s, s[::-1]]), np.stack([r, r[::-1]])
    batched = np.asarray(geometry.iou_3d(images, sb, rb, images, sb, rb, candidates=1000))
    assert batched.shape == (2, n, n)
    one = np.asarray(geometry.iou_3d(spread_out, s, r, spread_out, s, r))
    np.testing.assert_allclose(batched[0], one, atol=1e-6)
    np.testing.assert_allclose(batched[1], one[::-1, ::-1], atol=1e-6)


def test_sizes_change_iou():
    """The authors' IoU ignored the sizes: here a longer box must give a lower IoU."""
    eye = np.eye(3)
    ious = [
        iou1([0, 0, 0], [0.08] * 3, eye, [0.01, 0, 0], [0.08, 0.08, z], eye)
        for z in (0.08, 0.1, 0.12)
    ]
    assert ious[0] > ious[1] > ious[2] > 0
    assert ious[1] == pytest.approx(
        0.07 * 0.08 * 0.08 / (0.08**3 + 0.08 * 0.08 * 0.1 - 0.07 * 0.08 * 0.08), rel=1e-4
    )


def test_canonical_boxes_give_an_exact_prediction_iou_one():
    """Fruit boxes turned by a roll about their axes, then expressed in a camera: canonical,
    each is the box the network makes from the same centre, sizes and axis (IoU 1). As written,
    the roll counts: the camera turns about its z axis, which the canonical roll follows, so
    the box rolled by 45 degrees keeps that roll, and a square cross-section against itself
    turned 45 degrees has the IoU of a unit square and its rotated copy."""
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(6, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    roll = rng.uniform(0, np.pi / 2, 6)
    roll[0] = np.pi / 4
    c, s = np.cos(roll), np.sin(roll)
    about_x = np.zeros((6, 3, 3))
    about_x[:, 0, 0], about_x[:, 1, 1], about_x[:, 2, 2] = 1, c, c
    about_x[:, 1, 2], about_x[:, 2, 1] = -s, s
    sizes = np.tile([0.07, 0.08, 0.08], (6, 1))
    rolled = geometry.rotation_from_axis(axis) @ about_x
    world = geometry.Boxes(rng.normal(size=(6, 3)), sizes, rolled)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot_z(0.7), [0.2, 0.1, 3.0]
    moved = geometry.transform_boxes(world, pose)
    labels = geometry.canonical_boxes(moved)
    np.testing.assert_allclose(labels.axes, moved.axes, atol=1e-12)
    np.testing.assert_allclose(labels.sizes, sizes)
    np.testing.assert_allclose(labels.centers, moved.centers)
    pred = (labels.centers, sizes, geometry.rotation_from_axis(labels.axes))
    exact = geometry.paired_iou_3d(*pred, labels.centers, labels.sizes, labels.rotations)
    np.testing.assert_allclose(exact, 1.0, atol=1e-5)
    as_written = geometry.paired_iou_3d(*pred, moved.centers, moved.sizes, moved.rotations)
    assert float(as_written[0]) == pytest.approx(OCTAGON / (2 - OCTAGON), rel=1e-4)
    assert np.all(np.asarray(as_written[1:]) < 1 - 1e-3)
    again = geometry.canonical_boxes(labels)
    np.testing.assert_allclose(again.rotations, labels.rotations, atol=1e-12)
    # The cross-section is made square, the larger side size for both.
    lopsided = geometry.Boxes(moved.centers, np.tile([0.07, 0.08, 0.079], (6, 1)), moved.rotations)
    np.testing.assert_allclose(geometry.canonical_boxes(lopsided).sizes, sizes)


def _ray_cast_truncation(c, s, r, K, width, height, margin=120, step=0.5):
    """Slow reference: rays through a fine pixel grid over the image grown by `margin` px hit
    the ellipsoid (x - c)^T R diag(2 / s)^2 R^T (x - c) = 1 or not; the fraction of the hits
    outside [0, width] x [0, height]."""
    u, v = np.meshgrid(
        np.arange(-margin, width + margin, step) + step / 2,
        np.arange(-margin, height + margin, step) + step / 2,
    )
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    a = r @ np.diag((2.0 / s) ** 2) @ r.T
    qa = np.einsum("...i,ij,...j->...", rays, a, rays)
    qb = -2.0 * rays @ (a @ c)
    qc = c @ a @ c - 1.0
    hit = qb**2 - 4.0 * qa * qc >= 0
    inside = (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
    assert not hit[[0, -1]].any() and not hit[:, [0, -1]].any(), "grow the margin"
    return 1.0 - (hit & inside).sum() / hit.sum()


def test_box_truncation_against_ray_casting():
    K = np.array([[300.0, 0.0, 160.0], [0.0, 310.0, 100.0], [0.0, 0.0, 1.0]])
    w, h = 320, 200
    rng = np.random.default_rng(3)
    centers = [[0.0, 0.0, 0.6], [-0.32, 0.05, 0.6], [0.28, -0.2, 0.5], [0.2, 0.16, 0.45]]
    centers += [[-0.36, -0.22, 0.7], [0.1, 0.0, 0.3]]
    centers = np.array(centers)
    sizes = rng.uniform(0.05, 0.09, (len(centers), 3))
    rots = Rotation.random(len(centers), random_state=4).as_matrix()
    got = geometry.box_truncation(centers, sizes, rots, K, w, h)
    want = [
        _ray_cast_truncation(c, s, r, K, w, h) for c, s, r in zip(centers, sizes, rots, strict=True)
    ]
    assert got[0] == 0.0 and 0.2 < max(got) < 1.0
    np.testing.assert_allclose(got, want, atol=0.01)


def test_box_truncation_hand_cases():
    """Spheres on the optical axis image as circles about the principal point: put it at the
    image's edge, corner or centre and the fraction outside is known in closed form."""
    ball = lambda z, cx, cy, w, h, r=0.05: geometry.box_truncation(  # noqa: E731
        np.array([[0.0, 0.0, z]]), np.full((1, 3), 2 * r), np.eye(3)[None],
        np.array([[500.0, 0.0, cx], [0.0, 500.0, cy], [0.0, 0.0, 1.0]]), w, h,
    )[0]  # fmt: skip
    assert ball(1.0, 320, 240, 640, 480) == 0.0
    assert abs(ball(1.0, 0, 240, 640, 480) - 0.5) < 2e-3  # centre on the left edge
    assert abs(ball(1.0, 0, 0, 640, 480) - 0.75) < 2e-3  # on the corner
    assert ball(1.0, 900, 240, 640, 480) == 1.0  # wholly right of the image
    assert ball(-1.0, 320, 240, 640, 480) == 1.0  # behind the camera
    assert ball(0.02, 320, 240, 640, 480) == 1.0  # reaching behind the camera's plane
    # Radius rho = f r / sqrt(z^2 - r^2) = 400 px about the centre of a 640 x 2000 image: two
    # circular segments beyond chords 320 px from the centre lie outside.
    r = 0.05
    z = np.hypot(500 * r / 400, r)
    rho, d = 500 * r / np.sqrt(z**2 - r**2), 320.0
    np.testing.assert_allclose(rho, 400.0)
    segment = rho**2 * np.arccos(d / rho) - d * np.sqrt(rho**2 - d**2)
    want = 2 * segment / (np.pi * rho**2)
    assert abs(ball(z, 320, 1000, 640, 2000) - want) < 2e-3
