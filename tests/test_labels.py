"""Labels of one image (`orchard.labels`): a known box and calyx projected into a known camera
(hand-computed), culling, the calyx test, patches, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from freshnet_jax import geometry
from gsplat_jax.camera import Camera
from orchard import labels, occlusion, views
from orchard.annotations import FruitCloud, fruit_box
from tests import fruit_scene as fs

# Camera: world (x, y, z) -> camera (-y, x, z + 1); f = 100, principal point (50, 40), 100 x 80.
R = np.asarray([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
POSE = np.eye(4)
POSE[:3, :3], POSE[:3, 3] = R, [0.0, 0.0, 1.0]
K = np.asarray([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
CAM = Camera(K=K, cam_from_world=POSE, width=100, height=80)
CENTER_W = np.asarray([0.05, -0.1, 0.0])  # camera frame (0.1, 0.05, 1): pixel (60, 45)
AXIS_W = np.asarray([0.6, 0.0, -0.8])  # camera frame (0, 0.6, -0.8)
RADIUS = 0.04
SIZE = np.asarray([0.07, 0.08, 0.075])


def _sphere_depth(center_cam, radius, camera):
    """Exact z-depth [H, W] of a sphere's front (inf off it) through each pixel centre."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dc, dd = d @ center_cam, np.sum(d * d, -1)
    disc = dc**2 - dd * (center_cam @ center_cam - radius**2)
    with np.errstate(invalid="ignore"):
        t = (dc - np.sqrt(disc)) / dd
    return np.where(disc > 0, t, np.inf)


def _fruits(points=20000):
    rot = geometry.rotation_from_axis(AXIS_W)
    box = (CENTER_W, SIZE, rot, AXIS_W)
    behind = np.asarray([0.0, 0.0, -2.0])  # camera z = -1
    aside = np.asarray([0.0, -3.0, 0.0])  # camera x = 3: far right of the image
    clouds = [
        fs.cloud(7, CENTER_W, RADIUS, points, AXIS_W, tree=2),
        fs.cloud(8, behind, RADIUS, 500, AXIS_W),
        fs.cloud(9, aside, RADIUS, 500, AXIS_W),
    ]
    boxes = [box, (behind, SIZE, rot, AXIS_W), (aside, SIZE, rot, AXIS_W)]
    return labels.prepare_fruits(clouds, None, boxes)


def _paper():
    c = occlusion.default_config()
    c.method = "paper"
    return c


def test_known_box_and_calyx_project_to_hand_computed_pixels():
    scene = occlusion.SceneDepth(_sphere_depth(np.asarray([0.1, 0.05, 1.0]), RADIUS, CAM), None)
    lab = labels.image_labels(_fruits(), CAM, scene, _paper())
    assert lab.fruit_id.tolist() == [7] and lab.tree.tolist() == [2]
    np.testing.assert_allclose(lab.center[0], [0.1, 0.05, 1.0], atol=1e-12)
    np.testing.assert_allclose(lab.size[0], [0.07, 0.08, 0.08])  # the cross-section squared
    np.testing.assert_allclose(lab.axis[0], [0.0, 0.6, -0.8], atol=1e-12)
    # The camera frame's canonical roll (geometry.rotation_from_axis there): the second column
    # is the axis's complement towards camera z, (0, 0.48, 0.36) / 0.6; the third their cross.
    want = np.asarray([[0.0, 0.6, -0.8], [0.0, 0.8, 0.6], [1.0, 0.0, 0.0]]).T
    np.testing.assert_allclose(lab.rotation[0], want, atol=1e-12)
    assert lab.pitch[0] == pytest.approx(np.arcsin(0.8))
    assert lab.yaw[0] == pytest.approx(np.pi / 2)
    # Calyx: camera (0.1, 0.074, 0.968).
    np.testing.assert_allclose(lab.calyx_uv[0], [50 + 10 / 0.968, 40 + 7.4 / 0.968], atol=1e-9)
    assert lab.calyx_visible[0]
    # The sphere spans 4 px around (60, 45); points fill a disc of 1 px around their pixel.
    np.testing.assert_allclose(lab.bbox2d[0], [55, 40, 65, 50], atol=1)
    assert lab.occlusion[0] < 0.02
    assert 50 < lab.fruit_px[0] < 100


def test_occluder_hides_the_calyx_and_part_of_the_fruit():
    depth = _sphere_depth(np.asarray([0.1, 0.05, 1.0]), RADIUS, CAM)
    depth[45:, :] = np.minimum(depth[45:, :], 0.5)  # something in front of the lower half
    lab = labels.image_labels(_fruits(), CAM, occlusion.SceneDepth(depth, None), _paper())
    assert not lab.calyx_visible[0]  # calyx pixel row 47
    # Exactly the share of the fruit's silhouette (its points' z-buffer) in rows 45 and below.
    fruits = _fruits()
    pts = fruits.points[0] @ POSE[:3, :3].T + POSE[:3, 3]
    (sil,) = occlusion.point_silhouettes([pts], K, CAM.width, CAM.height, _paper())
    rows = sil.y0 + np.nonzero(sil.mask)[0]
    assert lab.occlusion[0] == pytest.approx(np.mean(rows >= 45), abs=1e-12)
    assert 0.4 < lab.occlusion[0] < 0.7 and lab.fruit_px[0] == len(rows)


def test_patch_labels_are_the_photo_labels_shifted():
    fruits = _fruits()
    scene = occlusion.SceneDepth(_sphere_depth(np.asarray([0.1, 0.05, 1.0]), RADIUS, CAM), None)
    photo = labels.image_labels(fruits, CAM, scene, _paper())
    x0, y0, size = 40, 30, 32
    patch_cam = views.patch_camera(CAM, x0, y0, size)
    patch_scene = occlusion.SceneDepth(views.crop_image(scene.depth, x0, y0, size), None)
    patch = labels.image_labels(fruits, patch_cam, patch_scene, _paper())
    np.testing.assert_allclose(patch.bbox2d + [x0, y0, x0, y0], photo.bbox2d)
    np.testing.assert_allclose(patch.calyx_uv + [x0, y0], photo.calyx_uv, atol=1e-9)
    for k in ("center", "rotation", "occlusion", "fruit_px", "calyx_visible"):
        np.testing.assert_allclose(getattr(patch, k), getattr(photo, k))
    # A patch beside the fruit has no labels; one cutting it clips the box.
    far = views.patch_camera(CAM, 0, 0, 30)
    empty = labels.image_labels(
        fruits, far, occlusion.SceneDepth(scene.depth[:30, :30], None), _paper()
    )
    assert len(empty) == 0
    cut = labels.image_labels(
        fruits,
        views.patch_camera(CAM, 60, 30, 20),
        occlusion.SceneDepth(scene.depth[30:50, 60:80], None),
        _paper(),
    )
    assert cut.bbox2d[0, 0] == 0 and cut.fruit_px[0] < photo.fruit_px[0]
    # The patch's left edge runs through the fruit's centre: about half of it is outside.
    assert photo.truncation[0] == patch.truncation[0] == 0.0
    assert 0.4 < cut.truncation[0] < 0.6


def test_world_boxes_come_from_fruit_box_once_per_fruit():
    calyx_dir = np.asarray([0.3, -0.2, -0.9])
    cloud = fs.cloud(1, [0.5, 0.2, 1.3], RADIUS, 3000, calyx_dir)
    fruits = labels.prepare_fruits([cloud])
    center, size, rot, axis = fruit_box(cloud.points, cloud.calyx)
    np.testing.assert_allclose(fruits.boxes.centers[0], center)
    np.testing.assert_allclose(fruits.boxes.rotations[0], rot)
    np.testing.assert_allclose(fruits.boxes.centers[0], [0.5, 0.2, 1.3], atol=1e-3)
    np.testing.assert_allclose(axis, calyx_dir / np.linalg.norm(calyx_dir), atol=1e-3)
    assert fruits.gaussians is None and fruits.owner is None


def test_in_frustum_keeps_every_fruit_whose_sphere_reaches_the_image():
    """Spheres scattered about the image's edges, wholly in front of the near plane: each one
    any point of whose doubled sphere projects inside the image is kept (a slow reference of
    100,000 surface points), and those far outside are not. The old bound, (x - r) / (z - r),
    culled a fruit at camera (0.783, 0, 1.0) whose silhouette shows 92 pixels of 600 x 400."""
    rng = np.random.default_rng(3)
    f = 24 / 35.9 * 600
    cam = Camera(K=np.array([[f, 0, 300.0], [0, f, 200.0], [0, 0, 1]]), cam_from_world=np.eye(4),
                 width=600, height=400)  # fmt: skip
    z = rng.uniform(0.3, 3.0, 300)
    edge = rng.uniform(0.5, 2.0, 300) * np.where(rng.uniform(size=300) < 0.5, 1.0, -1.0)
    x, y = edge * 300 / f * z, rng.uniform(-200, 200, 300) / f * z
    swap = rng.uniform(size=300) < 0.5  # half near the top or bottom edge instead
    x, y = (
        np.where(swap, rng.uniform(-300, 300, 300) / f * z, x),
        np.where(swap, edge * 200 / f * z, y),
    )
    centers = np.stack([np.append(x, 0.783), np.append(y, 0.0), np.append(z, 1.0)], -1)
    r = 0.04
    clouds = [fs.cloud(i, c, r, 50, [0, 0, -1.0]) for i, c in enumerate(centers)]
    boxes = [(c, np.full(3, 2 * r), np.eye(3), np.array([0, 0, -1.0])) for c in centers]
    fruits = labels.prepare_fruits(clouds, None, boxes)
    got = labels.in_frustum(fruits, cam, near=0.05)
    d = rng.normal(size=(100_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    reach = []
    for c, rad in zip(centers, fruits.radius, strict=True):
        p = c + 2 * rad * d
        u, v = f * p[:, 0] / p[:, 2] + 300, f * p[:, 1] / p[:, 2] + 200
        reach.append(np.any((u >= 0) & (u <= 600) & (v >= 0) & (v <= 400)))
    reach = np.asarray(reach)
    assert reach[-1] and got[-1]
    assert np.all(got[reach])  # conservative: nothing that reaches the image is culled
    assert np.count_nonzero(~got) >= 0.75 * np.count_nonzero(~reach)  # and not too loose


def test_fruit_whose_points_all_fall_outside_takes_its_silhouettes_box():
    """A cloud that covers only the far side of a fruit hanging over the right edge: no point
    projects inside the image, but the box's ellipsoid shows. bbox2d is the silhouette's
    box, not the zero-width box of the points clipped to the border."""
    cam = Camera(K=np.array([[500.0, 0, 300], [0, 500, 200], [0, 0, 1]]),
                 cam_from_world=np.eye(4), width=600, height=400)  # fmt: skip
    center = np.array([0.62, 0.0, 1.0])  # its centre projects to u = 610
    d = np.random.default_rng(0).normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = center + 0.04 * d[d[:, 0] > 0.3]
    cloud = FruitCloud(1, 0, pts, pts[np.argmax(pts[:, 0])])
    box = (center, np.full(3, 0.08), np.eye(3), np.array([1.0, 0, 0]))
    fruits = labels.prepare_fruits([cloud], None, [box])
    scene = occlusion.SceneDepth(np.full((400, 600), np.inf), None)
    lab = labels.image_labels(fruits, cam, scene, occlusion.default_config())
    assert len(lab) == 1 and lab.fruit_px[0] > 100
    x0, y0, x1, y1 = lab.bbox2d[0]
    # The sphere's left tangent: u = 300 + 500 tan(atan(0.62) - asin(0.04 / |c|)) = 586.94, so
    # the first pixel whose centre is inside is 587.
    assert x0 == 587 and x1 == 600
    assert 180 <= y0 < 185 and 215 < y1 <= 220


def test_bad_input_is_refused_with_the_fruits_id():
    good = fs.cloud(4, CENTER_W, RADIUS, 100, AXIS_W)
    bad = FruitCloud(5, 0, np.zeros((10, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="fruit 5: points"):
        labels.prepare_fruits([good, bad], None, [None, None])
    with pytest.raises(ValueError, match="fruit 6: gaussian_ids"):
        labels.prepare_fruits([FruitCloud(6, 0, good.points, good.calyx, None, np.arange(3))])
    flat = (CENTER_W, np.array([0.08, 0.0, 0.08]), np.eye(3), np.array([1.0, 0, 0]))
    with pytest.raises(ValueError, match="fruit 4: box sizes must be finite and positive"):
        labels.prepare_fruits([good], None, [flat])
    fruits = _fruits(points=500)
    ours = occlusion.default_config()
    ours.silhouette = "gaussians"
    with pytest.raises(ValueError, match="'gaussians' needs the splat"):
        labels.image_labels(fruits, CAM, occlusion.SceneDepth(np.ones((80, 100)), None), ours)
    with pytest.raises(ValueError, match="does not match the camera"):
        labels.image_labels(fruits, CAM, occlusion.SceneDepth(np.ones((8, 10)), None), _paper())
