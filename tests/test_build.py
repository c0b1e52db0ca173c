"""orchard.build: the dataset build from a scene, its splat and the 3D annotations."""

import json
import pathlib
import shutil
import types

import cv2
import numpy as np
import pytest

from configs import build_dataset
from gsplat_jax.io import colmap, ply
from gsplat_jax.io import scene as scene_io
from orchard import build, views
from orchard.dataset import read_dataset


def _config(scene, splat=""):
    c = build_dataset.get_config("smoke")
    c.orchard, c.splat = str(scene), str(splat)
    return c


def test_missing_trees_json_is_named(smoke_orchard, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(smoke_orchard, scene, ignore=shutil.ignore_patterns("trees.json"))
    with pytest.raises(ValueError, match="no trees.json"):
        build.build_datasets(_config(scene, tmp_path / "x.ply"), tmp_path / "out")


def test_unknown_annotation_source(smoke_orchard, tmp_path):
    c = _config(smoke_orchard)
    c.annotations.source = "guess"
    with pytest.raises(ValueError, match="annotations.source"):
        build.load_annotations(c, smoke_orchard, None, [], tmp_path)


@pytest.mark.parametrize("setting", ["depth_mode", "labels.depth_mode"])
def test_unknown_depth_mode_is_refused_before_any_work(smoke_orchard, tmp_path, setting):
    c = _config(smoke_orchard, tmp_path / "x.ply")
    node = c.labels if setting.startswith("labels.") else c
    node.depth_mode = "mean"
    with pytest.raises(ValueError, match=f"^{setting} must be one of"):
        build.build_datasets(c, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_share_visibility_without_gaussian_silhouettes_is_refused_before_any_work(
    smoke_orchard, tmp_path
):
    """'ours' runs (as the method, or for the report beside 'paper' on a simulated scene):
    'share' with the ellipsoid is refused at once; 'paper' on imported annotations passes the
    check (and fails later, on the missing splat file)."""
    c = _config(smoke_orchard, tmp_path / "x.ply")
    c.labels.visibility = "share"
    for method in ("ours", "paper"):
        c.labels.method = method
        with pytest.raises(ValueError, match="'share' needs labels.silhouette 'gaussians'"):
            build.build_datasets(c, tmp_path / "out")
        assert not (tmp_path / "out").exists()
    c.annotations.source = "clouds"
    with pytest.raises(FileNotFoundError):
        build.build_datasets(c, tmp_path / "out")


def test_read_truth_keys_by_image_and_fruit(smoke_orchard):
    truth = build.read_truth(smoke_orchard)
    first = json.loads((smoke_orchard / "visibility.jsonl").read_text().splitlines()[0])
    assert truth[(first["image"], first["fruit_id"])] == first["occlusion"]


class _Stop(Exception):
    """Ends a build early in the test below."""


@pytest.mark.parametrize("patch_size", [0, 64])
def test_build_original_gives_the_labels_the_photo_or_its_patch(
    smoke_orchard, tmp_path, monkeypatch, patch_size
):
    """The occlusion test of a photo (or a patch of it) gets that photo's pixels, for the
    colour refinement; stopped after the first photo's cameras, which leaves no dataset."""
    config = _config(smoke_orchard)
    config.patches.rows, config.patches.cols, config.patches.size = 2, 3, patch_size
    photos = colmap.load_colmap(smoke_orchard, downscale=int(config.downscale), test_every=0)
    camera = scene_io.cameras(photos)[0]
    expected = [scene_io.load_images(photos, [0])[0]]
    if patch_size:
        corners = views.patch_grid(camera.width, camera.height, 2, 3, patch_size)
        expected = [views.crop_image(expected[0], x0, y0, patch_size) for x0, y0 in corners]
    seen = []

    def scene_depth(splat, cam, cfg, owner, image=None, **kwargs):
        seen.append((cam, image))
        if len(seen) == len(expected):
            raise _Stop
        return None

    monkeypatch.setattr(build.occlusion, "scene_depth", scene_depth)
    monkeypatch.setattr(build.labels, "image_labels", lambda *a, **k: [])  # no labels
    monkeypatch.setattr(build, "_full_depth", lambda *a, **k: None)
    monkeypatch.setattr(build.masking, "split_by_tree", lambda *a, **k: [])
    fruits = types.SimpleNamespace(owner=None)
    with pytest.raises(_Stop):
        build.build_original(config, photos, None, fruits, [], {}, tmp_path / "original")
    assert list(tmp_path.iterdir()) == []
    assert len(seen) == len(expected)
    for (cam, image), want in zip(seen, expected, strict=True):
        assert image is not None and image.shape == (cam.height, cam.width, 3)
        np.testing.assert_array_equal(image, want)


def test_origin_unit_is_the_photo_of_every_patch():
    cam = types.SimpleNamespace(K=np.diag([100.0, 100.0, 1.0]), cam_from_world=np.eye(4),
                                width=300, height=200)  # fmt: skip
    patches = types.SimpleNamespace(rows=2, cols=3, size=120)
    suffixes = [sfx for sfx, _, _ in build._photo_cameras(cam, patches)]
    assert len(suffixes) == 6
    assert {build.origin_unit(f"DSC_0012.JPG{sfx}") for sfx in suffixes} == {"DSC_0012.JPG"}
    assert build.origin_unit("tree 3 view 7") == "tree 3 view 7"
    assert build.origin_unit("p_p2.jpg") == "p_p2.jpg"  # not a patch suffix


@pytest.mark.slow
def test_build_on_the_mesh_splat(smoke_orchard, tmp_path):
    """The whole build on the smoke orchard's near-perfect mesh splat: both datasets, split by
    tree, labels of the sample's tree only, black outside the tree mask, an occlusion report."""
    from configs import orchard as orchard_config
    from orchard import mesh_splat, synthetic_world

    cfg = orchard_config.get_config("smoke")
    splat = mesh_splat.mesh_to_gaussians(
        synthetic_world.build_world(cfg), cfg.render, max_gaussians=60_000
    )
    ply.write_ply(tmp_path / "splat.ply", splat)
    summary = build.build_datasets(_config(smoke_orchard, tmp_path / "splat.ply"), tmp_path / "b")
    trees = json.loads((smoke_orchard / "trees.json").read_text())["trees"]
    split_of = {t["id"]: t["split"] for t in trees}
    for source in ("original", "rendered"):
        ds = read_dataset(tmp_path / "b" / source)
        assert len(ds.samples) > 0
        for s in ds.samples:
            assert s.split == split_of[s.tree]
            lab = ds.labels(s)
            assert np.all(lab.tree == s.tree)
            assert np.all((lab.occlusion >= 0) & (lab.occlusion <= 1))
        if source == "original":
            s = ds.samples[0]
            img, depth = ds.image(s), ds.depth(s)
            assert np.all(img[depth == 0] == 0)  # masked pixels are black and have no depth
            # On the fruits (away from their edges) the depth of the near-perfect mesh splat
            # is the true surface's.
            errors = []
            for s in ds.samples:
                stem, depth = pathlib.Path(s.origin).stem, ds.depth(s)
                exact = cv2.imread(str(smoke_orchard / "depth" / f"{stem}.png"), -1) / 1000.0
                fruit = cv2.imread(str(smoke_orchard / "instances" / f"{stem}.png"), -1) > 0
                fruit = cv2.erode(fruit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                kept = (depth > 0) & (exact > 0) & fruit
                errors.append(np.abs(depth[kept] - exact[kept]))
            errors = np.concatenate(errors)
            assert errors.size >= 20
            assert np.median(errors) < 0.005
        else:  # an orbit view's image and depth are its tree splat's render (one pass)
            s = ds.samples[0]
            mode = _config(smoke_orchard).depth_mode  # what the build writes
            out, alpha = _tree_render(smoke_orchard, tmp_path / "splat.ply", s, mode)
            colour = np.clip(np.round(out[..., :3] * 255.0), 0, 255)
            assert np.abs(ds.image(s).astype(float) - colour).max() <= 1
            depth = np.where(alpha >= 0.5, out[..., 3], 0.0)
            np.testing.assert_allclose(ds.depth(s), depth, atol=5.1e-4)  # uint16 millimetres
            assert (ds.depth(s) > 0).mean() > 0.05
    report = json.loads((tmp_path / "b" / "occlusion_report.json").read_text())
    assert set(report) == {"paper", "ours"} and report["ours"]["n_labels"] > 0
    assert summary["num_annotations"] > 0
    assert (tmp_path / "b" / "annotations3d" / "annotations3d.json").exists()


def _tree_render(scene, splat_ply, sample, depth_mode):
    """(RGB+`depth_mode` render [H, W, 4], alpha [H, W]) of the sample's tree splat at its
    camera."""
    import jax.numpy as jnp

    from gsplat_jax import rendering
    from gsplat_jax.camera import Camera
    from orchard import annotations, tree_splats

    tree = {t.id: t for t in annotations.read_trees(scene / "trees.json")}[sample.tree]
    gs = tree_splats.tree_gaussians(ply.read_ply(splat_ply), tree, keep_capacity=True)
    cam = Camera(
        jnp.asarray(sample.K, jnp.float32), jnp.asarray(sample.cam_from_world, jnp.float32),
        sample.width, sample.height,
    )  # fmt: skip
    out, alpha, _ = rendering.render(gs, cam, render_mode="RGB+" + depth_mode)
    return np.asarray(out), np.asarray(alpha[..., 0])
