"""Occlusion rates (`orchard.occlusion`): the point z-buffer and the ellipsoid ray cast against
slow references, every method on a fruit half behind a plane of Gaussians, the holes that make
the paper's method read visible fruits as occluded, and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gsplat_jax import rendering
from orchard import labels, occlusion
from tests import fruit_scene as fs

CENTER = (0.0, 0.0, 1.0)
RADIUS = 0.04  # 24 px at f = 600, 1 m


def _config(method, **kw):
    c = occlusion.default_config()
    c.method = method
    c.update(kw)
    return c


def _slow_zbuffer(points, K, width, height, radius):
    """Obvious z-buffer of one fruit over the whole image: every point, every disc pixel."""
    depth = np.full((height, width), np.inf)
    r = int(np.floor(radius))
    for x, y, z in points:
        if z <= 0.01:
            continue
        u, v = int(np.floor(K[0, 0] * x / z + K[0, 2])), int(np.floor(K[1, 1] * y / z + K[1, 2]))
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                inside = 0 <= u + dx < width and 0 <= v + dy < height
                if dx * dx + dy * dy <= radius**2 and inside:
                    depth[v + dy, u + dx] = min(depth[v + dy, u + dx], z)
    return depth


@pytest.mark.parametrize("radius", [0.0, 1.5])
def test_point_silhouettes_match_a_slow_zbuffer(radius):
    rng = np.random.default_rng(1)
    cam = fs.camera(width=40, height=30, f=300.0)
    fruits = [
        rng.normal([0.02, 0.0, 1.0], 0.02, (150, 3)),
        rng.normal([0.1, 0.05, 1.0], 0.03, (150, 3)),  # partly outside the image
        rng.normal([0.0, 0.0, -1.0], 0.02, (20, 3)),  # behind the camera
    ]
    sils = occlusion.point_silhouettes(
        fruits, cam.K, 40, 30, _config("paper", point_radius_px=radius)
    )
    assert sils[2] is None
    for pts, s in zip(fruits[:2], sils[:2], strict=True):
        ref = _slow_zbuffer(pts, cam.K, 40, 30, radius)
        full = np.full((30, 40), np.inf)
        h, w = s.mask.shape
        full[s.y0 : s.y0 + h, s.x0 : s.x0 + w] = s.depth
        np.testing.assert_allclose(full, ref, rtol=1e-6)
        np.testing.assert_array_equal(np.isfinite(full), np.isfinite(ref))


_PLANE = fs.plane_discs((-0.1, 0.0), (-0.1, 0.1), 0.9)


def _half_scene():
    """The fruit, and a plane of Gaussians at z = 0.9 hiding its left half (x < 0)."""
    return fs.splat(fs.fruit_discs(CENTER, RADIUS), _PLANE)


def _scene(g, fruit_ids):
    """The full render of a splat whose Gaussians fruit_ids belong to fruit 0."""
    owner = np.full(g.capacity, -1)
    owner[fruit_ids] = 0
    return occlusion.scene_depth(g, fs.camera(), _config("ours", depth_mode="ED"), owner)


@pytest.fixture(scope="module")
def half():
    g, (fruit_ids, plane_ids) = _half_scene()
    return g, fruit_ids, plane_ids, _scene(g, fruit_ids)


@pytest.mark.parametrize(
    "method,visibility,points",
    [
        pytest.param("ours", "share", 1200, marks=pytest.mark.slow),  # ~40 s: 6 renders
        ("paper", "depth", 20000),
    ],
)
def test_fruit_half_behind_a_plane_reads_half_occluded(half, method, visibility, points):
    """The plane's edge is blurred by its Gaussians: its alpha is 0.5 about a pixel right of the
    fruit's centre column, so a little more than half the fruit is hidden. 'share' finds
    exactly the fruit pixels where the plane alone has alpha > 0.5; the depth test also counts
    the plane's faint fringe (alpha > tol / gap, about 0.25 here) as occluding, on expected
    depths; on median depths it agrees with 'share'."""
    g, fruit_ids, plane_ids, scene = half
    cam = fs.camera()
    config = _config(method, visibility=visibility, depth_mode="ED", silhouette="gaussians")
    ids = np.repeat(fruit_ids, -(-points // len(fruit_ids)))[:points]
    cloud = fs.cloud(3, CENTER, RADIUS, points, (0.6, 0, -0.8), ids)
    box = (np.asarray(CENTER), np.full(3, 2 * RADIUS), np.eye(3), np.asarray([1.0, 0, 0]))
    fruits = labels.prepare_fruits([cloud], g if method == "ours" else None, [box], config)
    lab = labels.image_labels(fruits, cam, scene, config)
    assert len(lab) == 1
    disc_px = np.pi * 24**2
    assert 0.85 * disc_px < lab.fruit_px[0] < 1.2 * disc_px
    np.testing.assert_allclose(lab.bbox2d[0], [7, 7, 57, 57], atol=1)
    if method == "ours":
        np.testing.assert_array_equal(np.nonzero(fruits.owner == 0)[0], fruit_ids)
        plane, _ = fs.splat(_PLANE)
        _, plane_alpha, _ = rendering.render(plane, cam, render_mode="ED")
        (sil,) = occlusion.gaussian_silhouettes([fruits.gaussians[0]], cam, config)
        h, w = sil.mask.shape
        hidden = np.asarray(plane_alpha)[sil.y0 : sil.y0 + h, sil.x0 : sil.x0 + w, 0] > 0.5
        assert lab.occlusion[0] == pytest.approx(hidden[sil.mask].mean(), abs=0.005)
        assert 0.52 < lab.occlusion[0] < 0.58
        config.visibility = "depth"
        depth_test = labels.image_labels(fruits, cam, scene, config)
        assert depth_test.occlusion[0] == pytest.approx(0.575, abs=0.02)
        # On median (and surface) depths the fringe is not in front (the plane is where its
        # alpha passes 0.5): the depth test then agrees with 'share'.
        for mode in ("MD", "SD"):
            config.depth_mode = mode
            md_scene = occlusion.scene_depth(g, cam, config, fruits.owner)
            md_test = labels.image_labels(fruits, cam, md_scene, config)
            assert md_test.occlusion[0] == pytest.approx(hidden[sil.mask].mean(), abs=0.01)
    else:
        assert lab.occlusion[0] == pytest.approx(0.575, abs=0.02)
    # The calyx, on the visible right half, tilted towards the camera.
    np.testing.assert_allclose(lab.calyx_uv[0], [32 + 600 * 0.024 / 0.968, 32], atol=1e-6)
    assert lab.calyx_visible[0]


def test_unoccluded_fruit_reads_visible_with_ours_but_not_with_a_holey_cloud():
    g, (fruit_ids,) = fs.splat(fs.fruit_discs(CENTER, RADIUS))
    cam = fs.camera()
    scene = _scene(g, fruit_ids)
    # Sparse points, one pixel each: the back of the fruit shows through the front's holes.
    pts, _ = fs.sphere_points(CENTER, RADIUS, 1500)
    sparse = _config("paper", point_radius_px=0.0)
    sil = occlusion.point_silhouettes([pts], cam.K, 64, 64, sparse)
    occ_sparse, _, _, _ = occlusion.rates(sil, scene, sparse)
    assert occ_sparse[0] > 0.05
    # A dense cloud with discs closes the holes; the fruit's own Gaussians have none.
    dense = _config("paper", point_radius_px=1.0)
    pts, _ = fs.sphere_points(CENTER, RADIUS, 20000)
    occ_dense, _, _, _ = occlusion.rates(
        occlusion.point_silhouettes([pts], cam.K, 64, 64, dense), scene, dense
    )
    assert occ_dense[0] < 0.02
    for visibility in ("share", "depth"):
        ours = _config("ours", visibility=visibility, silhouette="gaussians")
        sil = occlusion.gaussian_silhouettes([occlusion.fruit_gaussians(g, fruit_ids)], cam, ours)
        occ_ours, px, _, _ = occlusion.rates(sil, scene, ours, index=[0])
        assert occ_ours[0] < 0.01
        assert px[0] == pytest.approx(np.pi * 24**2, rel=0.12)


def test_gaussians_that_lent_the_cloud_a_few_points_from_elsewhere_are_not_the_fruits(half):
    """A cloud drawn from the fruit's Gaussians and from 40 of the plane's over its left half
    (a leaf 10-11 cm from the fruit's centre): the plane's are dropped (own_radius_factor), so
    the labels are those of the clean cloud; kept, they are rendered as the fruit and the rate
    moves (0.55 -> 0.65)."""
    g, fruit_ids, plane_ids, scene = half
    cam = fs.camera()
    config = _config("ours", visibility="share", depth_mode="ED", silhouette="gaussians")
    box = (np.asarray(CENTER), np.full(3, 2 * RADIUS), np.eye(3), np.asarray([1.0, 0, 0]))
    pm = np.asarray(g.means)[plane_ids]
    near = plane_ids[(pm[:, 0] > -0.04) & (np.abs(pm[:, 1]) < 0.05)]  # over the fruit's left
    ids = np.concatenate([np.repeat(fruit_ids, 2), near[::4][:40]])
    assert len(np.unique(ids)) == len(fruit_ids) + 40
    cloud = fs.cloud(3, CENTER, RADIUS, len(ids), (0.6, 0, -0.8), ids)
    clean = fs.cloud(
        3, CENTER, RADIUS, len(ids), (0.6, 0, -0.8), np.repeat(fruit_ids, 3)[: len(ids)]
    )
    results = {}
    for name, c, factor in [("mixed", cloud, 1.25), ("clean", clean, 1.25), ("kept", cloud, 1e9)]:
        config.own_radius_factor = factor
        fruits = labels.prepare_fruits([c], g, [box], config)
        results[name] = (fruits.owner, labels.image_labels(fruits, cam, scene, config))
    np.testing.assert_array_equal(np.nonzero(results["mixed"][0] == 0)[0], fruit_ids)
    for field in ("occlusion", "fruit_px", "bbox2d"):
        np.testing.assert_array_equal(
            getattr(results["mixed"][1], field), getattr(results["clean"][1], field)
        )
    assert (results["kept"][0] == 0).sum() == len(fruit_ids) + 40
    assert abs(results["kept"][1].occlusion[0] - results["clean"][1].occlusion[0]) > 0.05


def test_neighbours_recover_the_fruits_gaussians_of_an_imported_cloud():
    g, (fruit_ids, plane_ids) = _half_scene()
    means = np.asarray(g.means)
    found = occlusion.neighbour_ids(cKDTree(means), means[fruit_ids], radius=0.003)
    np.testing.assert_array_equal(found, fruit_ids)
    with pytest.raises(ValueError, match="out of range"):
        occlusion.fruit_gaussians(g, [len(means)])
    fg = occlusion.fruit_gaussians(g, fruit_ids)
    assert len(fg.means) >= len(fruit_ids) and np.count_nonzero(fg.opacities) == len(fruit_ids)


def test_occlusion_report_and_its_files(tmp_path):
    est, tru = [0.1, 0.5, 0.0, 0.9], [0.0, 0.6, 0.01, 0.9]
    rep = occlusion.occlusion_report(est, tru)
    assert rep["mae"] == pytest.approx((10 + 10 + 1 + 0) / 4)
    assert rep["bias"] == pytest.approx((10 - 10 - 1 + 0) / 4)
    assert rep["mean_on_unoccluded"] == pytest.approx(5.0)
    assert (rep["n_labels"], rep["n_unoccluded"]) == (4, 2)
    with pytest.raises(ValueError, match="estimates"):
        occlusion.occlusion_report([0.1], [0.1, 0.2])
    occlusion.write_report(tmp_path / "occlusion_report.json", {"ours": rep})
    assert json.loads((tmp_path / "occlusion_report.json").read_text())["ours"] == rep
    occlusion.write_scatter(tmp_path / "scatter.png", {"ours": (est, tru), "paper": (tru, tru)})
    assert (tmp_path / "scatter.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["occlusion_report.json", "scatter.png"]


def test_unknown_depth_mode_is_refused(half):
    g = half[0]
    config = occlusion.default_config()
    config.depth_mode = "mean"
    with pytest.raises(ValueError, match="labels.depth_mode must be one of"):
        occlusion.scene_depth(g, fs.camera(), config)


def test_scene_depth_with_rgb_is_one_pass_of_the_separate_renders(half):
    """scene_depth(..., rgb=True) (a novel view's image, depth and fruit channels in one pass)
    equals the colour render and the depth-only scene_depth, with SH of degree 2."""
    import dataclasses

    import jax.numpy as jnp

    g, fruit_ids, _, _ = half
    rng = np.random.default_rng(4)
    rest = rng.normal(0.0, 0.3, (g.capacity, 8, 3)).astype(np.float32)
    g = dataclasses.replace(g, sh=jnp.concatenate([g.sh, jnp.asarray(rest)], axis=1))
    assert g.sh_degree == 2
    pose = np.eye(4)
    pose[:3, 3] = [0.01, -0.02, 0.05]  # off the axis, so the SH directions vary
    cam = fs.camera(pose=pose)
    config = _config("ours", depth_mode="MD")
    owner = np.full(g.capacity, -1)
    owner[fruit_ids] = 0
    colour, _, _ = rendering.render(g, cam, render_mode="RGB")
    one = occlusion.scene_depth(g, cam, config, owner, rgb=True)
    ref = occlusion.scene_depth(g, cam, config, owner)
    assert ref.rgb is None
    np.testing.assert_allclose(one.rgb, np.asarray(colour), rtol=1e-5, atol=1e-6)
    assert float(np.std(np.asarray(colour)[..., 0])) > 0.05  # the SH terms matter
    np.testing.assert_array_equal(one.depth, ref.depth)
    np.testing.assert_allclose(one.alpha, ref.alpha, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(one.fruit_weight, ref.fruit_weight, atol=1e-6)
    np.testing.assert_allclose(one.fruit_index, ref.fruit_index, atol=1e-5)
    assert one.fruit_weight.max() > 0.9


@pytest.mark.slow  # ~30 s: compiles a render per crop width on purpose
def test_fruit_alone_renders_never_overflow_and_compile_once_per_size():
    """A fruit of huge Gaussians (each covering every tile of its crop) fits the buffer of
    `alone_capacity`; the compiled render equals the eager, exactly sized one; and crops of the
    same padded side but different sizes (a fruit clipped by images of different widths) reuse
    one compiled program (a host-side crop: slicing the device array compiled one per size)."""
    import logging

    import jax

    g, (ids,) = fs.splat(fs.fruit_discs(CENTER, RADIUS, n=200))
    big = occlusion.FruitGaussians(
        np.asarray(g.means, np.float32), np.asarray(g.quats, np.float32),
        np.full((200, 3), 0.03, np.float32), np.full(200, 0.9, np.float32),
    )  # fmt: skip
    side, capacity = 64, occlusion.alone_capacity(200, 64)
    K = fs.camera(width=side, height=side).K.astype(np.float32)
    depth, alpha, overflow = occlusion._alone_render(
        big.means, big.quats, big.scales, big.opacities, np.eye(4, dtype=np.float32), K,
        side=side, mode="MD", near=0.01,
    )  # fmt: skip
    ref, ref_alpha, info = rendering.rasterization(
        big.means, big.quats, big.scales, big.opacities, np.zeros((200, 1), np.float32),
        np.eye(4, dtype=np.float32), K, width=side, height=side, render_mode="MD",
    )  # fmt: skip
    assert not bool(overflow) and int(info["num_intersections"]) <= capacity
    assert int(info["num_intersections"]) > 0.9 * 16 * 200  # every Gaussian in all 16 tiles
    np.testing.assert_allclose(np.asarray(depth), np.asarray(ref), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(alpha), np.asarray(ref_alpha), rtol=1e-6)

    fruit = occlusion.fruit_gaussians(g, ids)
    config = _config("ours")
    # The fruit spans columns 8..56 of the 64-px view: images cut to fewer columns clip it.
    (first,) = occlusion.gaussian_silhouettes([fruit], _clipped_camera(50), config)
    shapes, compiled = {first.mask.shape}, []
    handler = logging.Handler()
    handler.emit = lambda record: compiled.append(record.getMessage())
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles():
            for width in (48, 46, 44, 42):
                (sil,) = occlusion.gaussian_silhouettes([fruit], _clipped_camera(width), config)
                shapes.add(sil.mask.shape)
    finally:
        logging.getLogger("jax").removeHandler(handler)
    assert len(shapes) == 5
    assert not [m for m in compiled if "Compiling" in m], compiled


def _clipped_camera(width: int):
    """fs.camera's 64 x 64 view with its image cut to `width` columns (principal point kept)."""
    import dataclasses

    return dataclasses.replace(fs.camera(64, 64), width=width)


# --------------------------------------------------------------------------- ellipsoids


def _boxes(centers, sizes, rotations):
    from freshnet_jax import geometry

    return geometry.Boxes(
        np.asarray(centers, np.float64), np.asarray(sizes, np.float64),
        np.asarray(rotations, np.float64),
    )  # fmt: skip


def _marched_entry(K, pose, center, rotation, semi, width, height, near):
    """Obvious ray cast: march each pixel-centre ray in 0.05 mm steps of camera z from `near`
    and bisect the first step that lands inside (a ray already inside at `near` entered before
    it: a miss). -> depth [H, W] (inf: miss)."""
    out = np.full((height, width), np.inf)
    ts = np.arange(near, 1.5, 5e-5)
    world_from_cam = np.linalg.inv(pose)
    for row in range(height):
        for col in range(width):
            d = np.array([(col + 0.5 - K[0, 2]) / K[0, 0], (row + 0.5 - K[1, 2]) / K[1, 1], 1.0])
            pts = (ts[:, None] * d) @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
            q = ((pts - center) @ rotation) / semi
            inside = np.nonzero((q * q).sum(-1) < 1.0)[0]
            if not len(inside) or inside[0] == 0:
                continue
            lo, hi = ts[inside[0] - 1], ts[inside[0]]
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                p = mid * d @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
                qm = ((p - center) @ rotation) / semi
                lo, hi = (lo, mid) if qm @ qm < 1.0 else (mid, hi)
            out[row, col] = hi
    return out


@pytest.mark.parametrize(
    "center_cam,euler,semi,near",
    [
        ((0.03, 0.01, 0.95), (30, 50, -20), (0.05, 0.025, 0.035), 0.01),  # clipped on the right
        ((-0.06, -0.045, 0.9), (-40, 10, 70), (0.03, 0.045, 0.02), 0.01),  # clipped top left
        ((0.0, 0.0, 0.52), (0, 0, 0), (0.04, 0.04, 0.04), 0.5),  # cut by the near plane
    ],
)
def test_ellipsoid_silhouette_matches_a_marched_ray_cast(center_cam, euler, semi, near):
    """A tilted ellipsoid seen by a turned camera, partly outside the 40 x 30 image, or
    straddling the near plane (a whole-image crop; rays that enter it before `near` miss):
    mask and entry depth of every pixel equal the marched rays'."""
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [5, -8, 3], degrees=True).as_matrix()
    pose[:3, 3] = [0.02, -0.01, 0.03]
    cam = fs.camera(width=40, height=30, f=300.0, pose=pose)
    rotation = Rotation.from_euler("zyx", euler, degrees=True).as_matrix()
    world_from_cam = np.linalg.inv(pose)
    center = world_from_cam[:3, :3] @ center_cam + world_from_cam[:3, 3]
    semi = np.asarray(semi)
    boxes = _boxes([center], [2 * semi], [rotation])
    (sil,) = occlusion.ellipsoid_silhouettes(boxes, cam, _config("ours", near_m=near))
    ref = _marched_entry(cam.K, pose, center, rotation, semi, 40, 30, near)
    full = np.full((30, 40), np.inf)
    h, w = sil.mask.shape
    assert sil.x0 + w <= 40 and sil.y0 + h <= 30
    full[sil.y0 : sil.y0 + h, sil.x0 : sil.x0 + w] = np.where(sil.mask, sil.depth, np.inf)
    np.testing.assert_array_equal(np.isfinite(full), np.isfinite(ref))
    assert 50 < np.isfinite(ref).sum() < 1100
    edges = [ref[:, 0], ref[:, -1], ref[0], ref[-1]]
    assert any(np.isfinite(e).any() for e in edges) or near > 0.1  # clipped by the image
    np.testing.assert_allclose(full[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-6)


def test_sphere_on_the_axis_is_its_exact_projected_disc():
    """A sphere of radius r at distance z on the optical axis projects to the circle of radius
    f r / sqrt(z^2 - r^2) about the principal point; its nearest pixels' rays enter it where the
    quadratic of the ray and the sphere says."""
    cam = fs.camera()
    (sil,) = occlusion.ellipsoid_silhouettes(
        _boxes([CENTER], [np.full(3, 2 * RADIUS)], [np.eye(3)]), cam, _config("ours")
    )
    full = np.zeros((64, 64), bool)
    h, w = sil.mask.shape
    full[sil.y0 : sil.y0 + h, sil.x0 : sil.x0 + w] = sil.mask
    v, u = np.mgrid[0:64, 0:64] + 0.5
    disc = (u - 32) ** 2 + (v - 32) ** 2 < (600 * RADIUS) ** 2 / (1 - RADIUS**2)
    np.testing.assert_array_equal(full, disc)
    # The four centre pixels' rays (slopes +-0.5 / 600 in x and y): |t d - c| = r, t their z.
    a = 1 + 2 * (0.5 / 600) ** 2
    nearest = (1 - np.sqrt(1 - a * (1 - RADIUS**2))) / a
    assert sil.depth[sil.mask].min() == pytest.approx(nearest, abs=1e-6)
    behind = _boxes([(0.0, 0.0, -1.0)], [np.full(3, 2 * RADIUS)], [np.eye(3)])
    assert occlusion.ellipsoid_silhouettes(behind, cam, _config("ours")) == [None]


@pytest.mark.parametrize("depth_mode", ["MD", "SD"])
def test_ellipsoid_fruit_half_behind_a_plane_reads_the_planes_cover(half, depth_mode):
    """The default 'ours' (ellipsoid in the fruit's box, depth test) on the half-hidden fruit:
    occluded exactly where the plane alone has alpha > 0.5 (where its median and surface
    depths place it); the fruit alone, without the plane, reads visible (on its expected
    depth)."""
    g, fruit_ids, _, _ = half
    cam = fs.camera()
    config = _config("ours", depth_mode=depth_mode)
    assert (config.silhouette, config.visibility) == ("ellipsoid", "depth")
    box = (np.asarray(CENTER), np.full(3, 2 * RADIUS), np.eye(3), np.asarray([1.0, 0, 0]))
    cloud = fs.cloud(3, CENTER, RADIUS, 1200, (0.6, 0, -0.8), fruit_ids)
    fruits = labels.prepare_fruits([cloud], None, [box], config)  # needs no splat
    owner = np.full(g.capacity, -1)
    owner[fruit_ids] = 0  # unused by the depth test; the render compiled for the others
    scene = occlusion.scene_depth(g, cam, config, owner)
    lab = labels.image_labels(fruits, cam, scene, config)
    (sil,) = occlusion.ellipsoid_silhouettes(fruits.boxes, cam, config)
    plane, _ = fs.splat(_PLANE)
    _, plane_alpha, _ = rendering.render(plane, cam, render_mode="ED")
    h, w = sil.mask.shape
    hidden = np.asarray(plane_alpha)[sil.y0 : sil.y0 + h, sil.x0 : sil.x0 + w, 0] > 0.5
    assert lab.fruit_px[0] == sil.mask.sum()
    assert lab.occlusion[0] == pytest.approx(hidden[sil.mask].mean(), abs=0.01)
    assert 0.5 < lab.occlusion[0] < 0.6
    alone, (ids,) = fs.splat(fs.fruit_discs(CENTER, RADIUS))
    clear = labels.image_labels(fruits, cam, _scene(alone, ids), config)
    assert clear.occlusion[0] < 0.01


def test_silhouette_settings_are_checked():
    cam = fs.camera()
    boxes = _boxes([CENTER], [np.full(3, 2 * RADIUS)], [np.eye(3)])
    with pytest.raises(ValueError, match="labels.silhouette must be one of"):
        occlusion.silhouettes("ours", cam, _config("ours", silhouette="mesh"), boxes=boxes)
    with pytest.raises(ValueError, match="'share' needs labels.silhouette 'gaussians'"):
        occlusion.silhouettes("ours", cam, _config("ours", visibility="share"), boxes=boxes)
    with pytest.raises(ValueError, match="'ellipsoid' needs the boxes"):
        occlusion.silhouettes("ours", cam, _config("ours"))
    with pytest.raises(ValueError, match="needs the splat"):
        occlusion.silhouettes("ours", cam, _config("ours", silhouette="gaussians"), boxes=boxes)
