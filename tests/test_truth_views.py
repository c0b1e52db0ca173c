"""orchard.truth_views: exact orbit views labelled from the synthetic orchard's truth."""

import json

import numpy as np
import pytest

from configs import build_dataset
from freshnet_jax.geometry import rotation_from_axis
from orchard import occlusion, truth_views, views
from orchard.dataset import read_dataset, truncation
from tests import hole_scene as scenes
from tests.hole_scene import HOLE, PLANE_Z, RADIUS, SPHERE_Z, F, H, K, W


@pytest.fixture(scope="module")
def hole_scene():
    return scenes.hole_scene()


def test_truth_labels_of_the_sphere_behind_the_hole(hole_scene):
    """The hand-built case: the fruit seen through the hole reads the visibility lines' exact
    rate; its box, axis and calyx are the truth's in the (identity) camera frame; alone (tree 0
    only: the post is transparent) it reads unoccluded."""
    renderer, full, photo = hole_scene
    lab = truth_views.truth_labels(renderer, full, photo, [0], occlusion.default_config())
    assert len(lab) == 1
    rho = F * RADIUS / np.sqrt(SPHERE_Z**2 - RADIUS**2)
    u, v = np.meshgrid(np.arange(W) + 0.5 - W / 2, np.arange(H) + 0.5 - H / 2)
    disc = int(np.sum(u**2 + v**2 < rho**2))
    seen = (2 * F * HOLE / PLANE_Z) ** 2  # the 20 x 20 pixel centres inside the hole's image
    assert lab.fruit_px[0] == disc
    assert lab.occlusion[0] == pytest.approx(1 - seen / disc, abs=1e-6)
    np.testing.assert_allclose(lab.center[0], [0, 0, SPHERE_Z])
    np.testing.assert_allclose(lab.size[0], [2 * RADIUS] * 3)
    np.testing.assert_allclose(lab.axis[0], [0, 0, -1])
    # Axis (0, 0, -1) is at the pole of the canonical roll's helper z, so y serves.
    np.testing.assert_allclose(lab.rotation[0], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(lab.calyx_uv[0], [W / 2, H / 2])
    assert lab.calyx_visible[0]  # through the hole
    assert lab.pitch[0] == pytest.approx(np.pi / 2)  # v = (.., .., -sin p) = (0, 0, -1)
    x0, y0, x1, y1 = lab.bbox2d[0]
    assert x1 - x0 == y1 - y0 == 2 * int(np.ceil(rho - 0.5))
    alone = renderer.render(K, np.eye(4), W, H, tree=0)
    lab = truth_views.truth_labels(renderer, alone, photo, [0], occlusion.default_config())
    assert lab.occlusion[0] == 0.0 and lab.calyx_visible[0]
    assert lab.truncation[0] == 0.0  # in the middle of the image


def test_truth_views_of_the_smoke_orchard(smoke_orchard, tmp_path):
    """The build's orbit grid and sample ids, splits by tree, labels of the view's tree only
    and equal to the orchard's annotations.json truth, black and depthless off the tree."""
    config = build_dataset.get_config("smoke")
    config.orchard = str(smoke_orchard)
    summary = truth_views.build_truth_views(config, tmp_path / "truth")
    ds = read_dataset(tmp_path / "truth")
    trees = json.loads((smoke_orchard / "trees.json").read_text())["trees"]
    per_tree = len(views.orbit_parameters(config.orbit))
    assert summary["views"] == len(ds.samples) == per_tree * len(trees)
    truth = {
        f["id"]: f for f in json.loads((smoke_orchard / "annotations.json").read_text())["fruits"]
    }
    split_of = {t["id"]: t["split"] for t in trees}
    n_labels = 0
    for s in ds.samples:
        assert s.split == split_of[s.tree] and s.id.startswith(f"t{s.tree:02d}_v")
        img, depth, lab = ds.image(s), ds.depth(s), ds.labels(s)
        assert np.all(img[depth == 0] == 0)
        assert np.all(lab.tree == s.tree)
        pose = np.asarray(s.cam_from_world)
        for i, fid in enumerate(lab.fruit_id):
            t = truth[int(fid)]
            np.testing.assert_allclose(
                lab.center[i], pose[:3, :3] @ t["center"] + pose[:3, 3], atol=1e-9
            )
            np.testing.assert_allclose(lab.axis[i], pose[:3, :3] @ t["axis"], atol=1e-9)
            # The camera frame's roll (the network's boxes' roll), not the world's.
            canonical = rotation_from_axis(lab.axis[i])
            np.testing.assert_allclose(lab.rotation[i], canonical, atol=1e-6)
            np.testing.assert_allclose(lab.size[i], t["size"], atol=1e-6)
        np.testing.assert_array_equal(lab.truncation, truncation(lab, s))
        n_labels += len(lab)
    assert n_labels == summary["labels"] > 0
