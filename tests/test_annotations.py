"""Tests of the annotation format (annotations.json, trees.json)."""

import json

import numpy as np
import pytest

from orchard import annotations as ann


def _fruit(i=0, axis=(0.0, 0.0, -1.0)):
    axis = np.asarray(axis, float)
    rot = np.stack([axis, [1.0, 0, 0], np.cross(axis, [1.0, 0, 0])], -1)
    return ann.FruitAnnotation(
        id=i, tree=1, center=np.array([0.1, 0.2, 1.5]), axis=axis,
        calyx=np.array([0.1, 0.2, 1.47]), size=np.array([0.06, 0.07, 0.07]), rotation=rot,
        mesh=f"meshes/fruit_{i:04d}.ply", extra=dict(variety="red"),
    )  # fmt: skip


def test_round_trip(tmp_path):
    fruits = [_fruit(0), _fruit(1)]
    ann.write_annotations(tmp_path / "annotations.json", fruits)
    back = ann.read_annotations(tmp_path / "annotations.json")
    assert [f.id for f in back] == [0, 1]
    np.testing.assert_allclose(back[0].rotation, fruits[0].rotation)
    assert back[1].mesh == "meshes/fruit_0001.ply" and back[1].extra == {"variety": "red"}
    trees = [ann.TreeBox(0, np.zeros(3), np.ones(3), np.eye(3), "train"),
             ann.TreeBox(1, np.ones(3), np.ones(3), np.eye(3), "test")]  # fmt: skip
    ann.write_trees(tmp_path / "trees.json", trees)
    doc = json.loads((tmp_path / "trees.json").read_text())
    assert doc["splits"] == {"train": [0], "val": [], "test": [1]}
    assert [t.split for t in ann.read_trees(tmp_path / "trees.json")] == ["train", "test"]
    assert ann.points_in_box(np.array([[0.4, 0, 0], [0.6, 0, 0]]), trees[0]).tolist() == [
        True,
        False,
    ]


def test_validation(tmp_path):
    bad = _fruit()
    bad.axis = np.array([0.0, 0.0, -2.0])
    with pytest.raises(ValueError, match="unit"):
        ann.write_annotations(tmp_path / "a.json", [bad])
    bad = _fruit()
    bad.rotation = bad.rotation[:, [1, 0, 2]]
    with pytest.raises(ValueError):
        ann.write_annotations(tmp_path / "a.json", [bad])
    with pytest.raises(ValueError, match="split"):
        ann.write_trees(
            tmp_path / "t.json", [ann.TreeBox(0, np.zeros(3), np.ones(3), np.eye(3), "x")]
        )
    assert not list(tmp_path.iterdir())


def test_reading_bad_files_names_the_file_and_row(tmp_path):
    path = tmp_path / "annotations.json"
    ann.write_annotations(path, [_fruit(0), _fruit(3)])
    doc = json.loads(path.read_text())
    doc["fruits"][1]["rotation"] = np.eye(3)[[1, 0, 2]].tolist()  # a reflection
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"^[^:]*annotations.json: fruit 3: rotation is not a"):
        ann.read_annotations(path)
    del doc["fruits"][1]["center"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"^[^:]*annotations.json: fruit row 1: KeyError 'cent"):
        ann.read_annotations(path)
    path.write_text('{"version": 1, "fruits": [')
    with pytest.raises(ValueError, match=r"annotations.json: not a JSON file"):
        ann.read_annotations(path)
    path.write_text("[]")
    with pytest.raises(ValueError, match=r"annotations.json: unsupported annotations version"):
        ann.read_annotations(path)
    trees = tmp_path / "trees.json"
    ann.write_trees(trees, [ann.TreeBox(4, np.zeros(3), np.ones(3), np.eye(3), "train")])
    doc = json.loads(trees.read_text())
    doc["trees"][0]["split"] = "tset"
    trees.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"^[^:]*trees.json: tree row 0: tree 4: unknown split"):
        ann.read_trees(trees)
    doc["trees"][0].update(split="train", center=[0.0, 1.0])
    trees.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"^[^:]*trees.json: tree row 0: cannot reshape"):
        ann.read_trees(trees)


# --- 3D annotations (FruitCloud folders), tree assignment, import, fruit boxes -------------


def _sphere_points(center, radius, n=400, seed=0, axis_scale=(1.0, 1.0, 1.0)):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(center) + radius * d * np.asarray(axis_scale)


_TREES = [
    ann.TreeBox(0, np.array([0.0, 0, 1]), np.array([1.0, 1, 2]), np.eye(3), "train"),
    ann.TreeBox(1, np.array([1.0, 0, 1]), np.array([1.0, 1, 2]), np.eye(3), "test"),
]


def _cloud(i=0, center=(0.1, 0.0, 1.0), tree=0, n=200, ids=True, colors=True):
    pts = _sphere_points(center, 0.035, n, seed=i).astype(np.float32)
    return ann.FruitCloud(
        id=i, tree=tree, points=pts, calyx=pts[min(7, n - 1)].astype(np.float64),
        colors=np.random.default_rng(i).random((n, 3)).astype(np.float32) if colors else None,
        gaussian_ids=np.arange(n, dtype=np.int64) * 3 + i if ids else None,
    )  # fmt: skip


def test_fruit_cloud_folder_round_trip(tmp_path):
    clouds = [_cloud(3, ids=False), _cloud(1, center=(1.2, 0.1, 1.5), tree=1, colors=False)]
    ann.write_fruit_clouds(tmp_path / "ann", clouds, trees=_TREES)
    back = ann.read_fruit_clouds(tmp_path / "ann", trees=_TREES)
    assert [c.id for c in back] == [1, 3] and [c.tree for c in back] == [1, 0]
    b1, b3 = back
    np.testing.assert_array_equal(b3.points, clouds[0].points)
    np.testing.assert_allclose(b3.calyx, clouds[0].calyx)
    np.testing.assert_allclose(b3.colors, clouds[0].colors, atol=0.5 / 255 + 1e-7)
    assert b3.gaussian_ids is None and b1.colors is None
    np.testing.assert_array_equal(b1.gaussian_ids, clouds[1].gaussian_ids)
    names = sorted(p.name for p in (tmp_path / "ann" / "points").iterdir())
    assert names == ["fruit_0001.gaussian_ids.npy", "fruit_0001.ply", "fruit_0003.ply"]
    # Rewriting replaces the folder whole and leaves no temporary folders behind.
    ann.write_fruit_clouds(tmp_path / "ann", clouds[:1])
    assert [c.id for c in ann.read_fruit_clouds(tmp_path / "ann")] == [3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ann"]


def test_fruit_cloud_validation_errors(tmp_path):
    far = _cloud(2)
    far.calyx = far.calyx + np.array([0.0, 0.0, 0.05])
    cases = [
        ([far], None, "fruit 2: calyx is [0-9.]+ mm from the nearest point"),
        ([_cloud(4, n=5)], None, "fruit 4: 5 points, fewer than"),
        ([_cloud(5), _cloud(5)], None, "fruit 5: duplicate"),
        ([_cloud(6, center=(3.0, 0, 1))], _TREES, "fruit 6: in no tree box"),
        ([_cloud(7, tree=1)], _TREES, "fruit 7: tree 1 recorded, but its points are in tree 0"),
    ]
    for clouds, trees, message in cases:
        with pytest.raises(ValueError, match=message):
            ann.write_fruit_clouds(tmp_path / "bad", clouds, trees=trees)
    assert not list(tmp_path.iterdir())  # nothing half-written
    ann.write_fruit_clouds(tmp_path / "ok", [_cloud(8)])
    with pytest.raises(ValueError, match=r"fruit 8 \(.*fruit_0008.ply\): calyx is"):
        ann.read_fruit_clouds(tmp_path / "ok", max_calyx_distance=-1.0)
    (tmp_path / "ok" / "points" / "fruit_0008.ply").unlink()
    with pytest.raises(ValueError, match="missing point file"):
        ann.read_fruit_clouds(tmp_path / "ok")
    with pytest.raises(ValueError, match="no annotations3d.json"):
        ann.read_fruit_clouds(tmp_path)


def test_assign_tree():
    pts = _sphere_points((0.45, 0, 1), 0.04)  # straddles the boundary x = 0.5: mostly tree 0
    assert ann.assign_tree(pts, _TREES) == 0
    assert ann.assign_tree(pts + [0.1, 0, 0], _TREES) == 1
    with pytest.raises(ValueError, match="fruit 9: in no tree box"):
        ann.assign_tree(pts + [0, 5, 0], _TREES, what="fruit 9")


def test_parse_and_import_the_authors_layout(tmp_path):
    from gsplat_jax.io import ply

    assert ann.parse_fruit_filename("tree3_12_345.ply") == ("tree3", 12, 345, None)
    assert ann.parse_fruit_filename("row_a_7_0_occluded_x.ply") == ("row_a", 7, 0, "occluded_x")
    for bad in ("apple.ply", "apple_12.ply", "_1_2.ply", "a_1_x.ply", "a_1_2.txt"):
        with pytest.raises(ValueError, match="not a fruit file name"):
            ann.parse_fruit_filename(bad)
    a, b = _cloud(0), _cloud(1, center=(1.1, 0, 1.2))
    folder = tmp_path / "fruits"
    folder.mkdir()
    ply.write_points_ply(folder / "apple_12_7.ply", a.points, a.colors)
    ply.write_points_ply(folder / "apple_4_19_check.ply", b.points, np.zeros_like(b.points))
    got = ann.import_fruit_folder(folder, _TREES)
    assert [(c.id, c.tree) for c in got] == [(4, 1), (12, 0)]
    np.testing.assert_allclose(got[1].calyx, a.points[7])
    np.testing.assert_allclose(got[0].calyx, b.points[19])
    ply.write_points_ply(folder / "apple_5_999.ply", a.points, a.colors)
    with pytest.raises(ValueError, match="calyx vertex index 999 is out of range"):
        ann.import_fruit_folder(folder, _TREES)
    (folder / "apple_5_999.ply").rename(folder / "apple_5.ply")
    with pytest.raises(ValueError, match="apple_5.ply: not a fruit file name"):
        ann.import_fruit_folder(folder, _TREES)


@pytest.mark.parametrize("one_sided", [False, True])
def test_fruit_box_on_analytic_spheroids(one_sided):
    from freshnet_jax import geometry

    rng = np.random.default_rng(1)
    center = np.array([0.3, -0.2, 1.4])
    axis = geometry.axis_from_pitch_yaw(0.4, -1.1)
    rot = geometry.rotation_from_axis(axis)
    semi = np.array([0.03, 0.04, 0.04])  # flattened along the axis, like an apple
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    local = d * semi
    if one_sided:  # seen from one side, perpendicular to the axis
        local = local[local[:, 1] > 0.005]
    pts = center + local @ rot.T
    calyx = center + semi[0] * axis
    c, size, r, a = ann.fruit_box(pts, calyx)
    assert np.linalg.norm(c - center) < 1e-4
    assert geometry.angle_between(a, axis) < 0.1
    np.testing.assert_allclose(r, rot, atol=1e-3)
    np.testing.assert_allclose(size, 2 * semi, atol=2e-3)
    with pytest.raises(ValueError, match="at least 5"):
        ann.fruit_box(pts[:3], calyx)


def test_fruit_box_holds_its_points_at_any_roll():
    """A cloud wider one way across the axis (semi-axes 4 and 2.5 cm): its box holds every
    point whatever the roll about the axis (labels take their camera's roll), which extents
    along two fixed side directions would not (the wide point at 45 degrees: 2.8 > 2.5 cm)."""
    from freshnet_jax import geometry

    rng = np.random.default_rng(2)
    center, axis = np.array([0.1, 0.2, 1.0]), np.array([0.0, 0.0, 1.0])
    rot = geometry.rotation_from_axis(axis)
    d = rng.normal(size=(2000, 3))
    local = d / np.linalg.norm(d, axis=1, keepdims=True) * [0.03, 0.04, 0.025]
    pts = center + local @ rot.T
    c, size, r, _ = ann.fruit_box(pts, center + 0.03 * axis)
    assert size[1] == size[2]
    for phi in np.linspace(0.0, np.pi, 9):
        turn = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
        assert np.all(np.abs((pts - c) @ (r @ turn)) <= size / 2 + 1e-9)


def test_fruit_box_against_the_synthetic_truth():
    """Truth meshes of the smoke orchard, sampled fully and one-sided (from the side and from a
    random direction): centre within a few mm of the truth, axis within a few degrees."""
    import trimesh

    from configs import orchard as orchard_config
    from freshnet_jax import geometry
    from orchard import synthetic_world as sw

    world = sw.build_world(orchard_config.get_config("smoke"))
    fr = world.fruits
    rng = np.random.default_rng(0)
    errors = {"full": [], "side": [], "random": []}
    for i in range(world.num_fruits):
        v, f, _ = world.fruit_mesh(i)
        mesh = trimesh.Trimesh(v, f, process=False)
        pts, face = trimesh.sample.sample_surface(mesh, 3000, seed=i)
        normals = mesh.face_normals[face]
        side = np.cross(fr.axis[i], rng.normal(size=3))
        views = {"full": None, "side": side, "random": rng.normal(size=3)}
        for name, view in views.items():
            keep = slice(None) if view is None else normals @ (view / np.linalg.norm(view)) > 0.1
            c, _, _, a = ann.fruit_box(pts[keep], fr.calyx[i])
            errors[name].append(
                (np.linalg.norm(c - fr.center[i]), geometry.angle_between(a, fr.axis[i]))
            )
    for name, e in errors.items():
        e = np.array(e)
        assert e[:, 0].max() < 0.005, (name, e[:, 0].max())
        assert e[:, 1].max() < 5.0, (name, e[:, 1].max())
        assert np.median(e[:, 0]) < 0.0025 and np.median(e[:, 1]) < 2.0, name
