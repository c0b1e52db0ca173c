"""Tests of the synthetic orchard's ray caster: exact depth, instances and occlusion rates."""

import numpy as np
import pytest

from configs import orchard as orchard_config
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard import synthetic_world as sw
from tests import hole_scene as scenes
from tests.hole_scene import HOLE, PLANE_Z, RADIUS, SPHERE_Z, F, H, K, W, plane_with_hole


@pytest.fixture(scope="module")
def hole_scene():
    return scenes.hole_scene()


def test_hole_scene_gives_the_exact_occlusion_rate(hole_scene):
    renderer, render, photo = hole_scene
    (line,) = capture.visibility(renderer, render, photo)
    # Visible: exactly the pixel centres inside the hole's image, |u - cx| < F * HOLE / PLANE_Z.
    half = F * HOLE / PLANE_Z
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    in_hole = np.sum(np.abs(u - W / 2) < half) * np.sum(np.abs(v - H / 2) < half)
    assert line["visible_pixels"] == in_hole == 400
    # All: the pixel centres inside the sphere's image, a disc of radius F R / sqrt(d^2 - R^2).
    rho = F * RADIUS / np.sqrt(SPHERE_Z**2 - RADIUS**2)
    uu, vv = np.meshgrid(u - W / 2, v - H / 2)
    disc = int(np.sum(uu**2 + vv**2 < rho**2))
    assert line["pixels"] == disc
    assert line["occlusion"] == pytest.approx(1 - 400 / disc, abs=1e-6)
    assert line["occlusion"] == pytest.approx(1 - (2 * half) ** 2 / (np.pi * rho**2), abs=0.01)


def test_depth_is_camera_z_not_ray_length(hole_scene):
    _, render, _ = hole_scene
    plane = render.material == sw.POST
    assert plane.sum() > 0.8 * W * H
    np.testing.assert_allclose(render.depth[plane], PLANE_Z, rtol=1e-6)
    fruit = render.fruit == 0
    assert np.all(render.depth[fruit] > SPHERE_Z - RADIUS - 1e-6)
    assert render.depth[H // 2, W // 2] == pytest.approx(SPHERE_Z - RADIUS, abs=1e-3)
    assert np.all(render.tree[fruit] == 0) and np.all(render.tree[plane] == -1)


def test_tilted_camera_depth_matches_geometry(hole_scene):
    renderer, _, _ = hole_scene
    # Camera 0.3 m to the side, yawed by 10 degrees: the plane's z-depth per pixel is known.
    a = np.deg2rad(10.0)
    rot = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    eye = np.array([0.3, 0.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, -rot @ eye
    r = renderer.render(K, pose, W, H)
    uv = sr.pixel_grid(0, 0, W, H)
    d_cam = np.stack([(uv[:, 0] - K[0, 2]) / F, (uv[:, 1] - K[1, 2]) / F, np.ones(len(uv))], -1)
    d_world = d_cam @ rot
    z_expected = (PLANE_Z - eye[2]) / d_world[:, 2]  # ray parameter = z-depth (d_cam.z = 1)
    plane = (r.material == sw.POST).ravel()
    np.testing.assert_allclose(r.depth.ravel()[plane], z_expected[plane], rtol=1e-5)


def test_fruit_alone_mask_covers_visible_pixels(hole_scene):
    renderer, render, photo = hole_scene
    (x0, y0, x1, y1), mask = renderer.fruit_mask(0, K, np.eye(4), W, H)
    visible = render.fruit == 0
    assert not np.any(visible[:y0]) and not np.any(visible[y1:])
    assert np.all(mask[visible[y0:y1, x0:x1]])
    # Its depth alone is the full render's where it is visible, and finite exactly on the mask.
    _, depth = renderer.fruit_depth(0, K, np.eye(4), W, H)
    np.testing.assert_array_equal(np.isfinite(depth), mask)
    seen = visible[y0:y1, x0:x1]
    np.testing.assert_allclose(depth[seen], render.depth[y0:y1, x0:x1][seen], rtol=1e-6)
    behind = np.eye(4)
    behind[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # looking away from the scene
    assert renderer.fruit_mask(0, K, behind, W, H) is None


def test_sky_has_no_depth_and_rgb_is_deterministic():
    config = orchard_config.get_config("smoke")
    config.world.backdrop.rows_per_side = 0
    world = sw.build_world(config)
    renderer = sr.Renderer(world, config.render)
    from gsplat_jax import camera

    pose = np.asarray(camera.look_at(np.array([0.0, -2.0, 1.5]), np.array([0.0, 0, 2.5])), float)
    a = renderer.render(K, pose, W, H)
    b = sr.Renderer(world, config.render).render(K, pose, W, H)
    assert a.rgb.tobytes() == b.rgb.tobytes()
    sky = a.material == sw.SKY
    assert sky.any() and np.all(a.depth[sky] == 0) and np.all(a.depth[~sky] > 0)
    assert np.all(a.fruit[sky] == -1)
    assert a.rgb.std() > 10, "textured"


def test_a_world_without_fruit_renders():
    pv, pf = plane_with_hole(HOLE, PLANE_Z)
    world = sw.custom_world([dict(vertices=pv, faces=pf, material=sw.POST)])
    renderer = sr.Renderer(world, orchard_config.get_config("smoke").render)
    out = renderer.render(K, np.eye(4), W, H)
    assert np.all(renderer.public_fruit == -1)
    assert np.isfinite(out.depth[H // 2, 0]) and out.depth[H // 2, 0] > 0


def test_tree_alone_render_lets_everything_else_through(hole_scene):
    """Tree 0 alone: the post plane (no tree) is transparent, so the whole sphere shows, at
    its exact depth, and nothing else; the full render is nearer or equal everywhere."""
    renderer, full, _ = hole_scene
    alone = renderer.render(K, np.eye(4), W, H, tree=0)
    hit = alone.face >= 0
    assert np.all(alone.tree[hit] == 0) and np.all(alone.fruit[hit] == 0)
    assert np.all(alone.tree[~hit] == -1) and np.all(alone.depth[~hit] == 0)
    (x0, y0, x1, y1), mask = renderer.fruit_mask(0, K, np.eye(4), W, H)
    np.testing.assert_array_equal(hit[y0:y1, x0:x1], mask)
    assert hit.sum() == mask.sum()
    np.testing.assert_allclose(alone.depth[H // 2, W // 2], SPHERE_Z - RADIUS, atol=1e-3)
    both = hit & (full.face >= 0)
    assert np.all(full.depth[both] <= alone.depth[both] + 1e-6)
    seen = full.fruit == 0  # where the full render sees the fruit, both agree exactly
    np.testing.assert_array_equal(alone.depth[seen], full.depth[seen])
    with pytest.raises(ValueError, match="no tree 3"):
        renderer.render(K, np.eye(4), W, H, tree=3)


def test_many_live_intersectors_share_one_device():
    # A scene per fruit stays cached for a whole capture; with a device per scene, ~1,000 live
    # scenes crashed the process (a 24-tree orchard). Each must still answer its own mesh.
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2]])
    scenes_ = [sr.Intersector(v + [0.0, 0.0, 0.001 * i], f, np.zeros(3)) for i in range(1500)]
    origins = np.array([[0.25, 0.25, -1.0]])
    dirs = np.array([[0.0, 0.0, 1.0]])
    for i in (0, 777, 1499):
        face, t, _, _ = scenes_[i].first_hit(origins, dirs)
        assert face[0] == 0
        assert t[0] == pytest.approx(1.0 + 0.001 * i, abs=1e-5)
