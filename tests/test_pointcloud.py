"""Tests of gsplat_jax.pointcloud: splat -> dense point cloud, crops, cloud files."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.stats
from scipy.spatial.transform import Rotation

from gsplat_jax import camera, pointcloud
from gsplat_jax import gaussians as gaussians_lib
from gsplat_jax import sh as sh_lib


def _gaussians():
    """Four Gaussians: two anisotropic rotated ones, one near-transparent, one dead."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 4))
    g = gaussians_lib.from_activated(
        means=np.array([[0.0, 0, 0], [1, 2, 3], [5, 5, 5], [9, 9, 9]]),
        quats=q / np.linalg.norm(q, axis=1, keepdims=True),
        scales=np.array([[0.1, 0.02, 0.05], [0.3, 0.2, 0.01], [1, 1, 1], [1, 1, 1]]),
        opacities=np.array([0.9, 0.5, 0.01, 0.9]),
        sh=sh_lib.rgb_to_sh0(np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])),
        alive=np.array([True, True, True, False]),
    )
    return g


def test_weights_and_counts():
    g = _gaussians()
    w = pointcloud.gaussian_weights(g)
    np.testing.assert_allclose(w[:2], [0.9 * np.pi * 0.1 * 0.05, 0.5 * np.pi * 0.3 * 0.2], 1e-5)
    assert w[2] == 0 and w[3] == 0  # transparent, dead
    vol = pointcloud.gaussian_weights(g, "volume")
    np.testing.assert_allclose(vol[0], 0.9 * 4 / 3 * np.pi * 0.1 * 0.02 * 0.05, 1e-5)
    counts = pointcloud.allocate_counts(w, 1001)
    assert counts.sum() == 1001 and counts[2] == counts[3] == 0
    np.testing.assert_allclose(counts[:2] / 1001, w[:2] / w.sum(), atol=1 / 1001)
    with pytest.raises(ValueError, match="positive weight"):
        pointcloud.allocate_counts(np.zeros(3), 5)


def test_points_follow_their_gaussians():
    g = _gaussians()
    cloud = pointcloud.sample_points(g, 4000, seed=1, max_sigma=2.0)
    assert cloud.points.shape == (4000, 3) and cloud.colors.shape == (4000, 3)
    counts = pointcloud.allocate_counts(pointcloud.gaussian_weights(g), 4000)
    np.testing.assert_array_equal(np.bincount(cloud.gaussian_ids, minlength=4), counts)
    # The rotation from scipy (xyzw order), not the module's own quat_to_rotmat.
    quats = np.asarray(g.quats, np.float64)
    rot = Rotation.from_quat(quats[:, [1, 2, 3, 0]]).as_matrix()
    scales = np.exp(np.asarray(g.log_scales, np.float64))
    # Each coordinate of a standard normal truncated to r <= 2 in 3D has variance
    # E[r^2 | r <= 2] / 3.
    chi = scipy.stats.chi(3)
    var = scipy.integrate.quad(lambda r: r * r * chi.pdf(r), 0, 2)[0] / chi.cdf(2) / 3
    for i in (0, 1):
        pts = cloud.points[cloud.gaussian_ids == i] - np.asarray(g.means[i])
        local = pts @ rot[i]
        maha = np.linalg.norm(local / scales[i], axis=1)
        assert maha.max() <= 2.0 + 1e-3
        # Truncated chi(3): P(r <= 1 | r <= 2) = 0.1987 / 0.7385.
        assert abs(np.mean(maha <= 1.0) - 0.2691) < 0.04
        np.testing.assert_allclose(local.mean(0) / scales[i], 0, atol=0.1)
        want = var * rot[i] @ np.diag(scales[i] ** 2) @ rot[i].T  # the world covariance
        got = np.cov(pts.T)
        np.testing.assert_allclose(got, want, atol=0.05 * np.abs(want).max())
    assert np.allclose(cloud.colors[cloud.gaussian_ids == 1], [0, 1, 0], atol=1e-6)


def test_chunking_does_not_change_the_points():
    g = _gaussians()
    a = pointcloud.sample_points(g, 1000, seed=3)
    b = pointcloud.sample_points(g, 1000, seed=3, chunk_size=64)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.gaussian_ids, b.gaussian_ids)
    c = pointcloud.sample_points(g, 1000, seed=4)
    assert not np.allclose(a.points, c.points)


def test_cloud_file_round_trip(tmp_path):
    cloud = pointcloud.sample_points(_gaussians(), 300, seed=0)
    path = tmp_path / "cloud.ply"
    pointcloud.write_point_cloud(path, cloud)
    back = pointcloud.read_point_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=0.5 / 255 + 1e-7)
    np.testing.assert_array_equal(back.gaussian_ids, cloud.gaussian_ids)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.gaussian_ids.npy", "cloud.ply"]
    pointcloud.write_point_cloud(tmp_path / "plain.ply", cloud, write_ids=False)
    assert (pointcloud.read_point_cloud(tmp_path / "plain.ply").gaussian_ids == -1).all()
    np.save(tmp_path / "cloud.gaussian_ids.npy", np.zeros(5, np.int64))
    with pytest.raises(ValueError, match="do not match"):
        pointcloud.read_point_cloud(path)
    # Written again without ids, the cloud loses the old sidecar: it is no longer its ids.
    pointcloud.write_point_cloud(path, cloud)
    pointcloud.write_point_cloud(path, cloud, write_ids=False)
    assert (pointcloud.read_point_cloud(path).gaussian_ids == -1).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply", "plain.ply"]


def test_crops_in_an_oriented_box():
    c, s = np.array([1.0, 2.0, 3.0]), np.array([0.4, 2.0, 0.2])
    a = np.deg2rad(30)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    local = np.array([[0.19, 0.9, 0.0], [0.21, 0.0, 0.0], [0.0, -0.99, 0.09], [0, 0, 0.11]])
    pts = c + local @ rot.T
    assert pointcloud.in_box(pts, c, s, rot).tolist() == [True, False, True, False]
    g = gaussians_lib.from_points(pts, np.full((4, 3), 0.5), sh_degree=0, capacity=6)
    small = pointcloud.crop_gaussians(g, c, s, rot)
    assert small.capacity == 2
    np.testing.assert_allclose(np.asarray(small.means), pts[[0, 2]], atol=1e-6)
    same = pointcloud.crop_gaussians(g, c, s, rot, keep_capacity=True)
    assert same.capacity == 6 and np.asarray(same.alive).tolist() == [1, 0, 1, 0, 0, 0]
    cloud = pointcloud.PointCloud(pts.astype(np.float32), np.zeros((4, 3)), np.arange(4))
    assert pointcloud.crop_points(cloud, c, s, rot).gaussian_ids.tolist() == [0, 2]


def test_render_colors_take_the_visible_surface():
    """A red wall in front of a green one: points on the red wall get red from the render, the
    hidden green points keep their DC colour, a point outside every image too."""
    n = 21
    xy = np.stack(np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n)), -1).reshape(-1, 2)
    front = np.concatenate([xy, np.full((len(xy), 1), 2.0)], 1)
    back = np.concatenate([xy, np.full((len(xy), 1), 3.0)], 1)
    rgb = np.concatenate(
        [np.tile([0.9, 0.1, 0.1], (len(xy), 1)), np.tile([0.1, 0.8, 0.1], (len(xy), 1))]
    )
    g = gaussians_lib.from_activated(
        np.concatenate([front, back]), np.tile([1.0, 0, 0, 0], (2 * len(xy), 1)),
        np.tile([0.08, 0.08, 0.005], (2 * len(xy), 1)), np.full(2 * len(xy), 0.99),
        sh_lib.rgb_to_sh0(rgb),
    )  # fmt: skip
    cam = camera.Camera(
        jnp.asarray(camera.intrinsics(20.0, 20.0, 16.0, 16.0)), jnp.eye(4), width=32, height=32
    )
    pts = np.array([[0.0, 0.0, 2.0], [0.1, -0.1, 3.0], [50.0, 0.0, 2.0]], np.float32)
    fallback = np.array([[0.0, 0.0, 1.0]] * 3, np.float32)
    out = pointcloud.render_colors(pts, g, [cam], fallback, depth_tolerance=0.1)
    np.testing.assert_allclose(out[0], [0.9, 0.1, 0.1], atol=0.05)
    np.testing.assert_array_equal(out[1:], fallback[1:])
