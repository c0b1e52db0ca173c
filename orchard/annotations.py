"""3D fruit annotations and tree boxes: the on-disk format (annotations.json, trees.json).

One annotation per fruit, in the world frame of the scene's poses (metres):

  annotations.json  {"version": 1, "frame": "world", "units": "m",
                     "fruits": [{"id", "tree", "center" [3], "axis" [3] (unit, centre -> calyx),
                                 "calyx" [3], "size" [3], "rotation" [3][3] (first column = axis),
                                 "mesh" (path relative to the file, optional), ...extra keys}]}
  trees.json        {"version": 1, "frame": "world", "units": "m",
                     "trees": [{"id", "center" [3], "size" [3], "rotation" [3][3], "split"}],
                     "splits": {"train": [tree ids], "val": [...], "test": [...]}}

Manual 3D annotations (FruitCloud: a fruit's cropped points and calyx point) live in a folder
ANN/annotations3d.json + ANN/points/fruit_ID.ply (see `write_fruit_clouds`); `fruit_box` turns one
into the fruit's 3D box. `size` and `rotation` form the 3D oriented box of DESIGN.md (full
extents along the rotation's columns). Extra keys are kept on read (in `extra`), so writers may
add fields.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import re
import shutil
import uuid

import numpy as np

from gsplat_jax import pointcloud
from gsplat_jax.io import atomic, ply

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")


@dataclasses.dataclass
class FruitAnnotation:
    """One fruit: centre [3], axis [3] unit (centre -> calyx), calyx [3], size [3],
    rotation [3, 3] (first column = axis), mesh path or None, extra fields."""

    id: int
    tree: int
    center: np.ndarray
    axis: np.ndarray
    calyx: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    mesh: str | None = None
    extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class FruitCloud:
    """One manual 3D annotation (the paper's unit of annotation effort), world frame, metres.

    Attributes:
      id: fruit id (unique in a scene).
      tree: id of the tree whose box holds the fruit.
      points: [P, 3] the fruit's points, cropped from the splat's dense point cloud.
      calyx: [3] the calyx point (a point of the cloud, chosen by the annotator).
      colors: [P, 3] float RGB in [0, 1] of the points, or None.
      gaussian_ids: [P] int index of the splat Gaussian each point was sampled from, or None
        (imported annotations: recovered by nearest Gaussian centre when needed).
    """

    id: int
    tree: int
    points: np.ndarray
    calyx: np.ndarray
    colors: np.ndarray | None = None
    gaussian_ids: np.ndarray | None = None


@dataclasses.dataclass
class TreeBox:
    """One tree's oriented box (centre [3], size [3], rotation [3, 3]) and its split."""

    id: int
    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    split: str


def validate_fruit(f: FruitAnnotation, atol: float = 1e-6) -> None:
    """Raises ValueError unless the axis is unit, the rotation orthonormal (right-handed) with
    the axis as first column, and the size positive."""
    if abs(np.linalg.norm(f.axis) - 1.0) > atol:
        raise ValueError(f"fruit {f.id}: axis is not a unit vector: {f.axis}")
    r = np.asarray(f.rotation)
    if not np.allclose(r.T @ r, np.eye(3), atol=atol) or np.linalg.det(r) < 0:
        raise ValueError(f"fruit {f.id}: rotation is not a rotation matrix")
    if not np.allclose(r[:, 0], f.axis, atol=atol):
        raise ValueError(f"fruit {f.id}: rotation's first column is not the axis")
    if np.any(np.asarray(f.size) <= 0):
        raise ValueError(f"fruit {f.id}: size must be positive: {f.size}")


def _floats(a) -> list:
    return np.round(np.asarray(a, np.float64), 9).tolist()


def write_annotations(path, fruits: list[FruitAnnotation]) -> None:
    """Writes annotations.json (validated, atomically)."""
    rows = []
    for f in fruits:
        validate_fruit(f)
        row = dict(
            id=int(f.id),
            tree=int(f.tree),
            center=_floats(f.center),
            axis=_floats(f.axis),
            calyx=_floats(f.calyx),
            size=_floats(f.size),
            rotation=_floats(f.rotation),
        )
        if f.mesh is not None:
            row["mesh"] = str(f.mesh)
        row.update(f.extra)
        rows.append(row)
    doc = dict(version=FORMAT_VERSION, frame="world", units="m", fruits=rows)
    atomic.write_json(path, doc, indent=1)


def _read_doc(path, what: str) -> dict:
    """The JSON document of `what` at `path` (FORMAT_VERSION), or a ValueError naming it."""
    try:
        doc = json.loads(pathlib.Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from e
    version = doc.get("version") if isinstance(doc, dict) else None
    if version != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported {what} version {version}")
    return doc


@contextlib.contextmanager
def _naming(path, where: str = ""):
    """Re-raises a bad row's KeyError, TypeError or ValueError as a ValueError naming `path`."""
    try:
        yield
    except (KeyError, TypeError, ValueError) as e:
        what = str(e) if type(e) is ValueError else f"{type(e).__name__} {e}"
        raise ValueError(f"{path}: {where}{what}") from e


def read_annotations(path) -> list[FruitAnnotation]:
    """Reads and validates annotations.json."""
    doc = _read_doc(path, "annotations")
    known = {"id", "tree", "center", "axis", "calyx", "size", "rotation", "mesh"}
    out = []
    with _naming(path):
        rows = list(doc["fruits"])
    for i, row in enumerate(rows):
        with _naming(path, f"fruit row {i}: "):
            f = FruitAnnotation(
                id=int(row["id"]),
                tree=int(row["tree"]),
                center=np.asarray(row["center"], np.float64),
                axis=np.asarray(row["axis"], np.float64),
                calyx=np.asarray(row["calyx"], np.float64),
                size=np.asarray(row["size"], np.float64),
                rotation=np.asarray(row["rotation"], np.float64),
                mesh=row.get("mesh"),
                extra={k: v for k, v in row.items() if k not in known},
            )
        with _naming(path):
            validate_fruit(f, atol=1e-5)
        out.append(f)
    return out


def write_trees(path, trees: list[TreeBox]) -> None:
    """Writes trees.json (boxes and the split lists), atomically."""
    rows, splits = [], {s: [] for s in SPLITS}
    for t in trees:
        if t.split not in SPLITS:
            raise ValueError(f"tree {t.id}: unknown split {t.split!r}")
        splits[t.split].append(int(t.id))
        rows.append(
            dict(
                id=int(t.id),
                center=_floats(t.center),
                size=_floats(t.size),
                rotation=_floats(t.rotation),
                split=t.split,
            )
        )
    doc = dict(version=FORMAT_VERSION, frame="world", units="m", trees=rows, splits=splits)
    atomic.write_json(path, doc, indent=1)


def read_trees(path) -> list[TreeBox]:
    """Reads trees.json (every tree's split one of SPLITS)."""
    doc = _read_doc(path, "trees")
    out = []
    with _naming(path):
        rows = list(doc["trees"])
    for i, r in enumerate(rows):
        with _naming(path, f"tree row {i}: "):
            out.append(TreeBox(
                id=int(r["id"]),
                center=np.asarray(r["center"], np.float64).reshape(3),
                size=np.asarray(r["size"], np.float64).reshape(3),
                rotation=np.asarray(r["rotation"], np.float64).reshape(3, 3),
                split=r["split"],
            ))  # fmt: skip
            if r["split"] not in SPLITS:
                raise ValueError(f"tree {r['id']}: unknown split {r['split']!r}, not {SPLITS}")
    return out


def points_in_box(points: np.ndarray, box: TreeBox) -> np.ndarray:
    """[N] bool: points [N, 3] inside the tree's oriented box (`pointcloud.in_box`)."""
    return pointcloud.in_box(points, box.center, box.size, box.rotation)


# ---------------------------------------------------------------------------------------------
# Manual 3D annotations (FruitCloud): one cropped point cloud and a calyx point per fruit.
#
#   ANN/annotations3d.json  {"version": 1, "frame": "world", "units": "m",
#                            "fruits": [{"id", "tree", "calyx" [3], "points": "points/fruit_ID.ply",
#                                        "num_points", "colors" (bool), "gaussian_ids" (path or
#                                        null)}]}
#   ANN/points/fruit_ID.ply                binary PLY: x y z float, red green blue uchar
#   ANN/points/fruit_ID.gaussian_ids.npy   int64 [P] (only when the cloud has Gaussian ids)
#
# A cloud without colours is written grey and read back with colors=None.
# ---------------------------------------------------------------------------------------------

ANNOTATIONS3D = "annotations3d.json"
_FILENAME = re.compile(r"^(?P<prefix>.+?)_(?P<id>\d+)_(?P<calyx>\d+)(?:_(?P<flag>.*\D.*))?$")


def assign_tree(points: np.ndarray, trees: list[TreeBox], min_fraction: float = 0.5,
                what: str = "fruit") -> int:  # fmt: skip
    """Id of the tree whose box holds the most of `points` [P, 3] (ties: the first tree).

    Raises ValueError (naming `what`) when no box holds at least `min_fraction` of them.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not trees:
        raise ValueError(f"{what}: no tree boxes to assign it to")
    if not len(points):
        raise ValueError(f"{what}: no points to assign to a tree")
    frac = np.array([points_in_box(points, t).mean() for t in trees])
    best = int(np.argmax(frac))
    if frac[best] < min_fraction:
        raise ValueError(
            f"{what}: in no tree box (best: tree {trees[best].id} holds {frac[best]:.0%} of its "
            f"{len(points)} points, {min_fraction:.0%} needed)"
        )
    return int(trees[best].id)


def validate_fruit_clouds(
    clouds: list[FruitCloud],
    trees: list[TreeBox] | None = None,
    *,
    min_points: int = 20,
    max_calyx_distance: float = 0.005,
    files: dict | None = None,
) -> None:
    """Raises ValueError naming the fruit (and its file, from `files` {id: path}) for: arrays
    of the wrong shape or non-finite values, fewer than `min_points` points, a calyx farther
    than `max_calyx_distance` (m) from the nearest point of its cloud, duplicate ids, and (given
    `trees`) a fruit in no tree box or in another tree's box than its `tree`."""
    from scipy.spatial import cKDTree

    seen = set()
    for c in clouds:
        where = f"fruit {c.id}" + (f" ({files[c.id]})" if files and c.id in files else "")
        if c.id in seen:
            raise ValueError(f"{where}: duplicate fruit id {c.id}")
        seen.add(c.id)
        pts = np.asarray(c.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{where}: points must be [P, 3], got {pts.shape}")
        if len(pts) < min_points:
            raise ValueError(f"{where}: {len(pts)} points, fewer than min_points={min_points}")
        calyx = np.asarray(c.calyx, np.float64)
        if calyx.shape != (3,) or not np.all(np.isfinite(calyx)):
            raise ValueError(f"{where}: calyx must be 3 finite numbers, got {c.calyx}")
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"{where}: non-finite point coordinates")
        if c.colors is not None and np.shape(c.colors) != pts.shape:
            raise ValueError(f"{where}: colors {np.shape(c.colors)} do not match points")
        if c.gaussian_ids is not None and np.shape(c.gaussian_ids) != (len(pts),):
            raise ValueError(f"{where}: gaussian_ids {np.shape(c.gaussian_ids)} do not match")
        dist = float(cKDTree(pts).query(calyx)[0])
        if dist > max_calyx_distance:
            raise ValueError(
                f"{where}: calyx is {dist * 1000:.1f} mm from the nearest point of its cloud "
                f"(max_calyx_distance={max_calyx_distance * 1000:.1f} mm)"
            )
        if trees is not None:
            tree = assign_tree(pts, trees, what=where)
            if tree != c.tree:
                raise ValueError(f"{where}: tree {c.tree} recorded, but its points are in tree "
                                 f"{tree}'s box")  # fmt: skip


def _cloud_name(fruit_id: int) -> str:
    return f"points/fruit_{int(fruit_id):04d}.ply"


def write_fruit_clouds(dirpath, clouds: list[FruitCloud], trees: list[TreeBox] | None = None,
                       **validation) -> None:  # fmt: skip
    """Writes the annotation folder (see above), validated (`validate_fruit_clouds` with
    `trees` and `validation` keywords), atomically: a temporary sibling folder renamed into
    place, replacing an earlier folder only once the new one is complete."""
    validate_fruit_clouds(clouds, trees, **validation)
    target = pathlib.Path(dirpath).absolute()
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        (tmp / "points").mkdir(parents=True)
        rows = []
        for c in sorted(clouds, key=lambda c: c.id):
            rel = _cloud_name(c.id)
            pts = np.asarray(c.points, np.float32)
            ids = None if c.gaussian_ids is None else np.asarray(c.gaussian_ids, np.int64)
            cols = np.full(pts.shape, 0.5, np.float32) if c.colors is None else c.colors
            cloud = pointcloud.PointCloud(pts, cols, np.zeros(len(pts), np.int64) if ids is None
                                          else ids)  # fmt: skip
            pointcloud.write_point_cloud(tmp / rel, cloud, write_ids=ids is not None)
            ids_rel = None
            if ids is not None:
                ids_rel = pathlib.Path(pointcloud.ids_path(tmp / rel)).relative_to(tmp).as_posix()
            rows.append(dict(id=int(c.id), tree=int(c.tree), calyx=_floats(c.calyx), points=rel,
                             num_points=len(pts), colors=c.colors is not None,
                             gaussian_ids=ids_rel))  # fmt: skip
        doc = dict(version=FORMAT_VERSION, frame="world", units="m", fruits=rows)
        (tmp / ANNOTATIONS3D).write_text(json.dumps(doc, indent=1) + "\n")
        atomic.replace_folder(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_fruit_clouds(dirpath, trees: list[TreeBox] | None = None,
                      **validation) -> list[FruitCloud]:  # fmt: skip
    """Reads and validates an annotation folder written by `write_fruit_clouds`."""
    root = pathlib.Path(dirpath)
    index = root / ANNOTATIONS3D
    if not index.exists():
        raise ValueError(f"{root}: no {ANNOTATIONS3D} (not a 3D annotation folder)")
    doc = _read_doc(index, "annotations3d")
    clouds, files = [], {}
    for i, row in enumerate(doc.get("fruits", [])):
        with _naming(index, f"fruit row {i}: "):
            path = root / row["points"]
            fruit_id, tree = int(row["id"]), int(row["tree"])
            calyx = np.asarray(row["calyx"], np.float64)
        if not path.exists():
            raise ValueError(f"{index}: fruit {fruit_id}: missing point file {path}")
        cloud = pointcloud.read_point_cloud(path)
        if len(cloud) != row.get("num_points", len(cloud)):
            raise ValueError(f"{path}: fruit {fruit_id}: {len(cloud)} points, the index says "
                             f"{row['num_points']}")  # fmt: skip
        ids = row.get("gaussian_ids")
        if ids is not None and not (root / ids).exists():
            raise ValueError(f"{index}: fruit {fruit_id}: missing Gaussian id file {root / ids}")
        files[fruit_id] = str(path)
        clouds.append(
            FruitCloud(
                id=fruit_id,
                tree=tree,
                points=cloud.points,
                calyx=calyx,
                colors=cloud.colors if row.get("colors", True) else None,
                gaussian_ids=cloud.gaussian_ids if ids is not None else None,
            )
        )
    validate_fruit_clouds(clouds, trees, files=files, **validation)
    return clouds


def parse_fruit_filename(name: str) -> tuple[str, int, int, str | None]:
    """`<prefix>_<fruitId>_<calyxVertexIndex>[_<flag>].ply` -> (prefix, fruit id, calyx vertex
    index, flag or None). The flag is free text that is not all digits (it may hold '_').

    Raises ValueError for names that do not parse.
    """
    stem = name[:-4] if name.lower().endswith(".ply") else None
    m = _FILENAME.match(stem) if stem else None
    if m is None:
        raise ValueError(
            f"{name}: not a fruit file name <prefix>_<fruitId>_<calyxVertexIndex>[_flag].ply"
        )
    return m["prefix"], int(m["id"]), int(m["calyx"]), m["flag"]


def import_fruit_folder(folder, trees: list[TreeBox], **validation) -> list[FruitCloud]:
    """Imports the authors' layout: one PLY per fruit named as in `parse_fruit_filename`, the
    calyx being the vertex with that index; the tree comes from the boxes (`assign_tree`).
    Returns the clouds sorted by id, validated (`validate_fruit_clouds` keywords)."""
    folder = pathlib.Path(folder)
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".ply")
    if not paths:
        raise ValueError(f"{folder}: no .ply files")
    clouds, files = [], {}
    for path in paths:
        _, fruit_id, calyx_index, _ = parse_fruit_filename(path.name)
        points, colors = ply.read_points_ply(path)
        if calyx_index >= len(points):
            raise ValueError(f"{path}: calyx vertex index {calyx_index} is out of range "
                             f"({len(points)} vertices)")  # fmt: skip
        if fruit_id in files:
            raise ValueError(f"{path}: fruit {fruit_id}: duplicate id (also {files[fruit_id]})")
        files[fruit_id] = str(path)
        tree = assign_tree(points, trees, what=f"fruit {fruit_id} ({path})")
        clouds.append(FruitCloud(fruit_id, tree, points, points[calyx_index].astype(np.float64),
                                 colors.astype(np.float32) / 255.0))  # fmt: skip
    clouds.sort(key=lambda c: c.id)
    validate_fruit_clouds(clouds, trees, files=files, **validation)
    return clouds


def fit_sphere(points: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, float]:
    """Least-squares sphere (centre [3], radius) through points [P, 3], P >= 4: the algebraic
    fit, refined by Gauss-Newton on the geometric distances |p - c| - r (the refinement is
    what makes partial, one-sided clouds come out right)."""
    p = np.asarray(points, np.float64)
    if len(p) < 4:
        raise ValueError(f"a sphere fit needs at least 4 points, got {len(p)}")
    a = np.concatenate([2 * p, np.ones((len(p), 1))], 1)
    sol = np.linalg.lstsq(a, np.sum(p * p, 1), rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 1e-12)))
    for _ in range(iterations):
        d = p - c
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        jac = np.concatenate([-d / dist[:, None], -np.ones((len(p), 1))], 1)
        step = np.linalg.lstsq(jac, -(dist - r), rcond=None)[0]
        c, r = c + step[:3], r + step[3]
        if np.abs(step).max() < 1e-9:
            break
    return c, abs(r)


def fit_spheroid(points: np.ndarray, calyx, f_scale: float = 0.002):
    """Spheroid about the fruit axis through points [P, 3]: centre c [3], semi-axis along the
    axis, semi-axis across it, with the axis tied to the calyx [3], a = normalize(calyx - c).

    Minimises the robust (soft L1, scale f_scale metres) residuals (rho - 1) sqrt(c_ax c_eq),
    rho = |((q.a) / c_ax, |q - (q.a) a| / c_eq)|, q = p - c, from the sphere fit. The shared
    axis makes one-sided clouds (a fruit seen from one side) come out right; the robust loss
    keeps the calyx basin and stem cavity from pulling the surface in.

    Returns (center [3], semi_axial, semi_equatorial).
    """
    from scipy.optimize import least_squares

    p = np.asarray(points, np.float64)
    calyx = np.asarray(calyx, np.float64)
    c0, r0 = fit_sphere(p)

    def residuals(x):
        c, ca, ra = x[:3], abs(x[3]) + 1e-9, abs(x[4]) + 1e-9
        a = calyx - c
        a = a / max(np.linalg.norm(a), 1e-12)
        q = p - c
        z = q @ a
        perp = np.linalg.norm(q - z[:, None] * a, axis=1)
        return (np.hypot(z / ca, perp / ra) - 1.0) * np.sqrt(ca * ra)

    sol = least_squares(residuals, np.r_[c0, r0, r0], loss="soft_l1", f_scale=f_scale)
    return sol.x[:3], abs(float(sol.x[3])), abs(float(sol.x[4]))


def fruit_box(points: np.ndarray, calyx) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 3D oriented box of one fruit from its points [P, 3] and calyx [3] (any frame).

    centre: the spheroid fit about the calyx axis (`fit_spheroid`); axis = normalize(calyx -
    centre); rotation = freshnet_jax.geometry.rotation_from_axis(axis) (first column the axis);
    size: 2 max |coordinate| of the points along the axis, and twice their largest distance
    from the axis for both side sizes, i.e. the box symmetric about the centre that holds every
    point at any roll about the axis (a one-sided cloud still gives the whole fruit's extents;
    see `freshnet_jax.geometry.canonical_boxes`). On the synthetic orchard's truth meshes, the
    centre is within ~2 mm of the truth (3-9 mm when only the calyx or stem half is seen), the
    axis within ~1.5 degrees (< 5).

    Returns (center [3], size [3], rotation [3, 3], axis [3]), float64.
    """
    from freshnet_jax import geometry

    p = np.asarray(points, np.float64)
    if len(p) < 5:
        raise ValueError(f"a fruit box needs at least 5 points, got {len(p)}")
    center, _, _ = fit_spheroid(p, calyx)
    d = np.asarray(calyx, np.float64) - center
    if np.linalg.norm(d) < 1e-9:
        raise ValueError("the calyx coincides with the fitted fruit centre: no axis")
    axis = d / np.linalg.norm(d)
    rotation = geometry.rotation_from_axis(axis)
    q = p - center
    along = q @ axis
    radial = np.linalg.norm(q - along[:, None] * axis, axis=1)
    size = 2 * np.array([np.abs(along).max(), radial.max(), radial.max()])
    return center, size, rotation, axis
