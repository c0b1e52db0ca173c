"""Tests for gsplat_jax.io.colmap and the shared scene helpers, on tiny pycolmap models."""

import os

import cv2
import numpy as np
import pycolmap
import pytest

from gsplat_jax.camera import camera_center, look_at, project_points, transform_points
from gsplat_jax.io.colmap import load_colmap
from gsplat_jax.io.scene import (
    SceneError,
    cameras,
    check_image_file,
    image_header_size,
    load_images,
    scene_extent,
    split_indices,
)

# (model, width, height, params): different sizes per camera, odd sizes on purpose.
CAMERAS = {
    1: ("PINHOLE", 64, 48, [50.0, 52.0, 32.5, 23.75]),
    2: ("SIMPLE_PINHOLE", 66, 47, [49.0, 33.0, 23.5]),
}
NUM_IMAGES = 10
RADIUS = 4.0


def _poses(n=NUM_IMAGES):
    angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    eyes = np.stack([RADIUS * np.cos(angles), RADIUS * np.sin(angles), 0.5 + 0 * angles], -1)
    return [look_at(eye, (0.0, 0.0, 0.0)).astype(np.float64) for eye in eyes]


def _points():
    rng = np.random.default_rng(0)
    return rng.uniform(-0.5, 0.5, (7, 3)), rng.integers(0, 256, (7, 3), dtype=np.uint8)


def _rigid(pose):
    return pycolmap.Rigid3d(np.asarray(pose[:3], np.float64))


def make_model(root, fmt="bin", cams=None, n_images=NUM_IMAGES, prefix=""):
    """Writes root/images/*.png and root/sparse/0; image ids run opposite to the name order."""
    cams = CAMERAS if cams is None else cams
    rec = pycolmap.Reconstruction()
    for cid, (model, w, h, params) in cams.items():
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(camera_id=cid, model=model, width=w, height=h, params=params)
        )
    cam_ids = sorted(cams)
    for i, pose in enumerate(_poses(n_images)):
        name = f"{prefix}img_{i:02d}.png"
        cid = cam_ids[i % len(cam_ids)]
        image = pycolmap.Image(name=name, camera_id=cid, image_id=n_images - i)
        rec.add_image_with_trivial_frame(image, _rigid(pose))
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        _, w, h, _ = cams[cid]
        cv2.imwrite(str(root / "images" / name), np.full((h, w, 3), 10 * i, np.uint8))
    for xyz, rgb in zip(*_points(), strict=True):
        rec.add_point3D(xyz, pycolmap.Track(), rgb)
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True, exist_ok=True)
    (rec.write if fmt == "bin" else rec.write_text)(str(model_dir))
    return rec


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_round_trip(tmp_path, fmt):
    make_model(tmp_path, fmt)
    scene = load_colmap(tmp_path)
    assert scene.names == tuple(f"img_{i:02d}.png" for i in range(NUM_IMAGES))
    assert scene.image_paths[3] == os.path.join(tmp_path, "images", "img_03.png")
    for i, pose in enumerate(_poses()):
        model, w, h, params = CAMERAS[1 + i % 2]
        fx, fy, cx, cy = params if model == "PINHOLE" else [params[0], *params]
        np.testing.assert_array_equal(
            scene.Ks[i], np.float32([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        )
        np.testing.assert_allclose(scene.cam_from_world[i], pose, atol=1e-6)
        assert (scene.widths[i], scene.heights[i]) == (w, h)
    points, colors = _points()
    np.testing.assert_allclose(scene.points, points.astype(np.float32), atol=1e-7)
    np.testing.assert_array_equal(scene.colors, colors)
    assert scene.points.dtype == np.float32 and scene.colors.dtype == np.uint8
    assert scene.Ks.dtype == np.float32 and scene.cam_from_world.dtype == np.float32
    images = load_images(scene, [0, 1])
    assert [im.shape for im in images] == [(48, 64, 3), (47, 66, 3)]
    assert images[1].dtype == np.uint8 and images[1][0, 0, 0] == 10


def test_names_with_folders(tmp_path):
    make_model(tmp_path, n_images=3, prefix="cam_a/")
    scene = load_colmap(tmp_path)
    assert scene.names == ("cam_a/img_00.png", "cam_a/img_01.png", "cam_a/img_02.png")
    cv2.imwrite(str(tmp_path / "images" / "cam_a" / "x.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(SceneError, match="x.png"):
        load_colmap(tmp_path)


def test_image_header_size(tmp_path):
    image = np.zeros((37, 53, 3), np.uint8)
    cases = {
        "a.png": [],
        "b.jpg": [],
        "c.jpg": [cv2.IMWRITE_JPEG_PROGRESSIVE, 1],
        "d.bmp": [],
    }
    for name, flags in cases.items():
        cv2.imwrite(str(tmp_path / name), image, flags)
    assert image_header_size(str(tmp_path / "a.png")) == (53, 37)
    assert image_header_size(str(tmp_path / "b.jpg")) == (53, 37)
    assert image_header_size(str(tmp_path / "c.jpg")) == (53, 37)
    assert image_header_size(str(tmp_path / "d.bmp")) is None  # cv2.haveImageReader covers it
    check_image_file(str(tmp_path / "d.bmp"), (1, 1))
    (tmp_path / "e.jpg").write_bytes(b"\xff\xd8\xff")
    assert image_header_size(str(tmp_path / "e.jpg")) is None
    (tmp_path / "f.png").write_bytes(b"")
    assert image_header_size(str(tmp_path / "f.png")) is None
    (tmp_path / "g.png").write_bytes((tmp_path / "a.png").read_bytes()[:20])
    assert image_header_size(str(tmp_path / "g.png")) is None
    (tmp_path / "h.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x00")  # bad segment length
    assert image_header_size(str(tmp_path / "h.jpg")) is None


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_downscale_keeps_pixel_centres(tmp_path, factor):
    make_model(tmp_path)
    full = load_colmap(tmp_path)
    scene = load_colmap(tmp_path, downscale=factor)
    np.testing.assert_array_equal(scene.widths, full.widths // factor)
    np.testing.assert_array_equal(scene.heights, full.heights // factor)
    # A point on the centre of downscaled pixel (bx, by) near the bottom-right corner.
    i = 1  # camera 2: 66 x 47, neither divisible by 3 or 4
    bx, by = int(scene.widths[i]) - 1, int(scene.heights[i]) - 1
    uv_full = np.array([(bx + 0.5) * factor, (by + 0.5) * factor])
    K, pose = full.Ks[i].astype(np.float64), full.cam_from_world[i].astype(np.float64)
    ray = np.linalg.solve(K, [*uv_full, 1.0])
    world = np.linalg.solve(pose, [*(2.0 * ray), 1.0])[:3]
    uv_full_back, _ = project_points(transform_points(world, pose), K)
    uv_small, z = project_points(transform_points(world, pose), scene.Ks[i].astype(np.float64))
    np.testing.assert_allclose(uv_full_back, uv_full, atol=1e-9)
    np.testing.assert_allclose(uv_small, uv_full / factor, atol=1e-5)
    assert z > 0
    # The image agrees: a white block over those full-resolution pixels lands on pixel (bx, by).
    image = np.zeros((47, 66, 3), np.uint8)
    image[by * factor : (by + 1) * factor, bx * factor : (bx + 1) * factor] = 255
    cv2.imwrite(scene.image_paths[i], image)
    small = load_images(scene, [i])[0]
    assert small.shape == (scene.heights[i], scene.widths[i], 3)
    assert small[by, bx, 0] == 255 and small.sum() == 3 * 255


def test_inter_area_is_block_mean(tmp_path):
    make_model(tmp_path)
    scene = load_colmap(tmp_path, downscale=3)
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (47, 66, 3), dtype=np.uint8)
    cv2.imwrite(scene.image_paths[1], image)
    small = load_images(scene, [1])[0].astype(np.float64)
    rgb = image[:45, :66, ::-1].astype(np.float64)
    blocks = rgb.reshape(15, 3, 22, 3, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(small, blocks, atol=0.51)


def test_split_every_eighth(tmp_path):
    make_model(tmp_path)
    scene = load_colmap(tmp_path)
    np.testing.assert_array_equal(scene.test_indices, [0, 8])
    np.testing.assert_array_equal(scene.train_indices, [1, 2, 3, 4, 5, 6, 7, 9])
    assert len(load_colmap(tmp_path, test_every=0).test_indices) == 0
    np.testing.assert_array_equal(load_colmap(tmp_path, test_every=3).test_indices, [0, 3, 6, 9])
    train, test = split_indices(23, 8)
    np.testing.assert_array_equal(test, [0, 8, 16])
    assert len(train) == 20
    for bad in (1, -1, 2.5, "x", None):
        with pytest.raises(SceneError, match="test_every"):
            split_indices(10, bad)


def test_cameras_and_extent(tmp_path):
    make_model(tmp_path)
    scene = load_colmap(tmp_path, downscale=2)
    cams = cameras(scene)
    assert len(cams) == NUM_IMAGES
    assert (cams[1].width, cams[1].height) == (33, 23)
    np.testing.assert_allclose(np.asarray(cams[1].K), scene.Ks[1])
    centres = camera_center(scene.cam_from_world.astype(np.float64))
    np.testing.assert_allclose(np.linalg.norm(centres[:, :2], axis=1), RADIUS, atol=1e-5)
    # Training cameras only (as 3DGS); the full ring of 10 is centred on the z axis.
    assert scene_extent(scene, np.arange(NUM_IMAGES)) == pytest.approx(1.1 * RADIUS, rel=1e-5)
    train = centres[scene.train_indices]
    expected = 1.1 * np.linalg.norm(train - train.mean(0), axis=1).max()
    assert scene_extent(scene) == pytest.approx(expected, rel=1e-6)


def test_errors_on_folders_and_models(tmp_path):
    with pytest.raises(SceneError, match="data folder does not exist") as e:
        load_colmap(tmp_path / "nope")
    assert str(tmp_path / "nope") in str(e.value)
    (tmp_path / "images").mkdir()
    with pytest.raises(SceneError, match="no COLMAP model folder") as e:
        load_colmap(tmp_path)
    assert str(tmp_path / "sparse" / "0") in str(e.value)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.bin").write_bytes(b"")
    with pytest.raises(SceneError, match="incomplete COLMAP model") as e:
        load_colmap(tmp_path)
    assert str(model) in str(e.value)
    for name in ("cameras", "images", "points3D"):
        (model / f"{name}.bin").write_bytes(b"garbage!")
    with pytest.raises(SceneError, match="cannot read the COLMAP model") as e:
        load_colmap(tmp_path)
    assert str(model) in str(e.value)
    pycolmap.Reconstruction().write(str(model))
    with pytest.raises(SceneError, match="no cameras") as e:
        load_colmap(tmp_path)
    assert str(model) in str(e.value)
    make_model(tmp_path, n_images=0)
    with pytest.raises(SceneError, match="no registered images") as e:
        load_colmap(tmp_path)
    assert str(model) in str(e.value)


def test_errors_on_images(tmp_path):
    make_model(tmp_path)
    images = tmp_path / "images"
    for bad in (0, -2, 1.5, "2"):
        with pytest.raises(SceneError, match="downscale"):
            load_colmap(tmp_path, downscale=bad)
    os.rename(images, tmp_path / "elsewhere")
    with pytest.raises(SceneError, match="image folder does not exist") as e:
        load_colmap(tmp_path)
    assert str(images) in str(e.value)
    os.rename(tmp_path / "elsewhere", images)

    (images / "img_03.png").unlink()
    with pytest.raises(SceneError, match="1 of 10 images named by the model") as e:
        load_colmap(tmp_path)
    assert str(images / "img_03.png") in str(e.value)

    (images / "img_03.png").write_text("not an image")
    with pytest.raises(SceneError, match="not an image file") as e:
        load_colmap(tmp_path)
    assert str(images / "img_03.png") in str(e.value)

    cv2.imwrite(str(images / "img_03.png"), np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(SceneError, match="image is 32x24 but its camera is 66x47") as e:
        load_colmap(tmp_path)
    assert str(images / "img_03.png") in str(e.value)

    cv2.imwrite(str(images / "img_03.png"), np.zeros((47, 66, 3), np.uint8))
    cv2.imwrite(str(images / "stranger.jpg"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SceneError, match="1 file.* that the model .* does not know") as e:
        load_colmap(tmp_path)
    assert str(images) in str(e.value) and "stranger.jpg" in str(e.value)
    (images / "notes.txt").write_text("hello")
    with pytest.raises(SceneError, match=r"2 file.*\(1 of them not image files\)"):
        load_colmap(tmp_path)
    with pytest.warns(UserWarning, match="stranger.jpg"):
        scene = load_colmap(tmp_path, allow_unregistered=True)
    assert scene.num_images == NUM_IMAGES


def test_corrupt_image_fails_on_decode(tmp_path):
    make_model(tmp_path)
    path = tmp_path / "images" / "img_00.png"
    path.write_bytes(path.read_bytes()[:40])  # header intact, data cut
    scene = load_colmap(tmp_path)  # the cheap check reads the header only
    with pytest.raises(SceneError, match="cannot decode") as e:
        load_images(scene, [0])
    assert str(path) in str(e.value)


def test_distorted_model_refused_with_instructions(tmp_path):
    cams = {1: ("SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.05])}
    make_model(tmp_path, cams=cams, n_images=3)
    with pytest.raises(SceneError, match="SIMPLE_RADIAL") as e:
        load_colmap(tmp_path)
    message = str(e.value)
    assert "colmap image_undistorter" in message and "pycolmap.undistort_images" in message
    assert str(tmp_path / "sparse" / "0") in message and "undistort=True" in message


def test_zero_distortion_is_pinhole(tmp_path):
    cams = {1: ("OPENCV", 64, 48, [50.0, 51.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0])}
    make_model(tmp_path, cams=cams, n_images=3)
    scene = load_colmap(tmp_path)
    np.testing.assert_array_equal(scene.Ks[0], [[50, 0, 32], [0, 51, 24], [0, 0, 1]])


def test_undistort_into_cache(tmp_path):
    data, cache = tmp_path / "data", tmp_path / "cache"
    cams = {1: ("SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.05])}
    make_model(data, cams=cams, n_images=3)
    before = sorted(p for p in data.rglob("*"))
    scene = load_colmap(data, undistort=True, cache_dir=cache)
    assert sorted(p for p in data.rglob("*")) == before  # nothing written beside the data
    assert all(p.startswith(str(cache)) for p in scene.image_paths)
    assert scene.names == ("img_00.png", "img_01.png", "img_02.png")
    for i, pose in enumerate(_poses(3)):
        np.testing.assert_allclose(scene.cam_from_world[i], pose, atol=1e-6)
    assert scene.Ks[0, 0, 0] == scene.Ks[0, 1, 1]
    images = load_images(scene)
    assert images[0].shape == (scene.heights[0], scene.widths[0], 3)
    marker = next(cache.rglob(".complete"))
    stamp = marker.stat().st_mtime_ns
    again = load_colmap(data, undistort=True, cache_dir=cache, downscale=2)
    assert marker.stat().st_mtime_ns == stamp and again.image_paths == scene.image_paths
    # An incomplete earlier attempt (no marker) is replaced, leaving no temporary behind.
    out = marker.parent
    marker.unlink()
    (out / "junk").write_text("x")
    load_colmap(data, undistort=True, cache_dir=cache)
    assert (out / ".complete").exists() and not (out / "junk").exists()
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]


def test_undistort_keeps_a_copy_another_process_finished_meanwhile(tmp_path, monkeypatch):
    data, cache = tmp_path / "data", tmp_path / "cache"
    make_model(data, cams={1: ("SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.05])}, n_images=2)
    load_colmap(data, undistort=True, cache_dir=cache)
    out = next(cache.rglob(".complete")).parent
    (out / "theirs").write_text("in use")
    (out / ".complete").unlink()  # as if it were still being made when this process started
    real = pycolmap.undistort_images

    def racing(output_path, *args, **kwargs):
        real(output_path, *args, **kwargs)
        (out / ".complete").write_text("")  # the other process finishes first

    monkeypatch.setattr(pycolmap, "undistort_images", racing)
    load_colmap(data, undistort=True, cache_dir=cache)
    assert (out / "theirs").read_text() == "in use"  # not deleted under the other process
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]


def test_bust(bust_path):
    scene = load_colmap(bust_path, downscale=4)
    assert scene.num_images == 23
    np.testing.assert_array_equal(scene.test_indices, [0, 8, 16])
    assert len(scene.train_indices) == 20 and len(scene.points) > 0
    assert len(set(zip(scene.full_sizes[:, 0], scene.full_sizes[:, 1], strict=True))) > 1
    np.testing.assert_array_equal(scene.widths, scene.full_sizes[:, 0] // 4)
    rec = pycolmap.Reconstruction(str(bust_path / "sparse" / "0"))
    index = {im.image_id: scene.names.index(im.name) for im in rec.images.values()}
    observed = 0
    for point in rec.points3D.values():
        for element in point.track.elements:
            i = index[element.image_id]
            uv, z = project_points(
                transform_points(point.xyz, scene.cam_from_world[i].astype(np.float64)),
                scene.Ks[i].astype(np.float64),
            )
            assert z > 0
            assert 0 <= uv[0] < scene.widths[i] and 0 <= uv[1] < scene.heights[i]
            # COLMAP keypoints use the same +0.5 convention: they scale by 1/4 too.
            keypoint = rec.images[element.image_id].points2D[element.point2D_idx].xy
            np.testing.assert_allclose(uv, keypoint / 4, atol=0.5)
            observed += 1
    assert observed > 1000
    image = load_images(scene, [0])[0]
    assert image.shape == (scene.heights[0], scene.widths[0], 3)
