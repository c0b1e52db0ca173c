"""Tests of orchard.annotator (simulated manual 3D annotations) and orchard.tree_splats, on a
mesh splat of the smoke orchard."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from configs import orchard as orchard_config
from gsplat_jax import pointcloud
from gsplat_jax.io import ply
from orchard import annotations as ann
from orchard import annotator, mesh_splat, tree_splats
from orchard import synthetic_world as sw

pytestmark = pytest.mark.slow  # builds the smoke orchard and a mesh splat (~15 s CPU, more wall)


@pytest.fixture(scope="module")
def splat_and_cloud(smoke_orchard):
    """A coarse mesh splat of the smoke orchard (fine on the fruit) and its dense cloud."""
    config = orchard_config.get_config("smoke")
    world = sw.build_world(config)
    g = mesh_splat.mesh_to_gaussians(
        world, config.render, spacing_m=0.05, fruit_spacing_m=0.006, sky_spacing_deg=None
    )
    trees = ann.read_trees(smoke_orchard / "trees.json")
    box = trees[0]
    g = pointcloud.crop_gaussians(g, box.center, box.size, box.rotation)
    cloud = pointcloud.sample_points(g, 200_000, seed=0)
    return g, cloud, trees


def test_simulated_annotations_follow_the_truth(smoke_orchard, splat_and_cloud, tmp_path):
    _, cloud, trees = splat_and_cloud
    truth = ann.read_annotations(smoke_orchard / "annotations.json")
    skipped = {}
    config = annotator.AnnotatorConfig(tolerance_m=0.005, min_points=30)
    clouds = annotator.simulate_annotations(cloud, truth, smoke_orchard, config, skipped)
    tree0 = [f for f in truth if f.tree == 0]
    assert {c.id for c in clouds} | set(skipped) == {f.id for f in truth}
    assert len(clouds) >= len(tree0) - 1  # the cloud holds tree 0 only
    assert all(f.id in skipped for f in truth if f.tree != 0)
    by_id = {f.id: f for f in truth}
    calyx_err = []
    for c in clouds:
        f = by_id[c.id]
        mesh = trimesh.load(smoke_orchard / f.mesh, process=False, force="mesh")
        dense, _ = trimesh.sample.sample_surface(mesh, 400_000, seed=99)  # ~0.2 mm apart
        dist, _ = cKDTree(dense).query(c.points)
        assert dist.max() < 0.0055, (c.id, dist.max())
        calyx_err.append(np.linalg.norm(c.calyx - f.calyx))
        assert c.tree == f.tree and np.any(np.all(c.points == c.calyx.astype(np.float32), 1))
        assert c.gaussian_ids.shape == (len(c.points),) and c.colors.shape == c.points.shape
    # Measured: 1.3-4.4 mm (median 2.8 mm) with ~450 points per fruit.
    assert np.median(calyx_err) < 0.0035 and np.max(calyx_err) < 0.006
    # They are valid annotations, and the fruit boxes from them match the truth.
    ann.write_fruit_clouds(tmp_path / "ann", clouds, trees=trees)
    back = ann.read_fruit_clouds(tmp_path / "ann", trees=trees)
    assert [c.id for c in back] == sorted(c.id for c in clouds)
    for c in clouds:
        center, _, _, axis = ann.fruit_box(c.points, c.calyx)
        assert np.linalg.norm(center - by_id[c.id].center) < 0.008, c.id
    with pytest.raises(ValueError, match="mesh file"):
        bad = [ann.FruitAnnotation(**{**vars(truth[0]), "mesh": "meshes/none.ply"})]
        annotator.simulate_annotations(cloud, bad, smoke_orchard)


def test_tree_splats(smoke_orchard, splat_and_cloud, tmp_path):
    g, cloud, trees = splat_and_cloud
    paths = tree_splats.write_tree_splats(g, trees[:1], tmp_path / "trees")
    back = ply.read_ply(paths[0])
    assert back.capacity == g.capacity
    np.testing.assert_allclose(np.asarray(back.means), np.asarray(g.means))
    away = ann.TreeBox(7, np.array([0.0, 20.0, 1.0]), np.ones(3), np.eye(3), "train")
    with pytest.raises(ValueError, match="tree 7: its box holds no Gaussian"):
        tree_splats.write_tree_splats(g, [away], tmp_path / "trees")
    parts = tree_splats.tree_clouds(cloud, trees)
    # Points spill past the box by up to 2 sigma of their Gaussian (the coarse ground ones).
    assert len(parts[0]) > 0.8 * len(cloud) and len(parts[1]) < len(cloud) // 10
