"""3D fruit annotations and tree boxes: the on-disk format (annotations.json, trees.json).

One annotation per fruit, in the world frame of the scene's poses (metres):

  annotations.json  {"version": 1, "frame": "world", "units": "m",
                     "fruits": [{"id", "tree", "center" [3], "axis" [3] (unit, centre -> calyx),
                                 "calyx" [3], "size" [3], "rotation" [3][3] (first column = axis),
                                 "mesh" (path relative to the file, optional), ...extra keys}]}
  trees.json        {"version": 1, "frame": "world", "units": "m",
                     "trees": [{"id", "center" [3], "size" [3], "rotation" [3][3], "split"}],
                     "splits": {"train": [tree ids], "val": [...], "test": [...]}}

`size` and `rotation` form the 3D oriented box of DESIGN.md (full extents along the rotation's
columns). Extra keys are kept on read (in `extra`), so writers may add fields.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np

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


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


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
    _atomic_write_text(pathlib.Path(path), json.dumps(doc, indent=1) + "\n")


def read_annotations(path) -> list[FruitAnnotation]:
    """Reads and validates annotations.json."""
    doc = json.loads(pathlib.Path(path).read_text())
    if doc.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported annotations version {doc.get('version')}")
    known = {"id", "tree", "center", "axis", "calyx", "size", "rotation", "mesh"}
    out = []
    for row in doc["fruits"]:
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
    _atomic_write_text(pathlib.Path(path), json.dumps(doc, indent=1) + "\n")


def read_trees(path) -> list[TreeBox]:
    """Reads trees.json."""
    doc = json.loads(pathlib.Path(path).read_text())
    if doc.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported trees version {doc.get('version')}")
    return [
        TreeBox(
            id=int(r["id"]),
            center=np.asarray(r["center"], np.float64),
            size=np.asarray(r["size"], np.float64),
            rotation=np.asarray(r["rotation"], np.float64),
            split=r["split"],
        )
        for r in doc["trees"]
    ]


def points_in_box(points: np.ndarray, box: TreeBox) -> np.ndarray:
    """[N] bool: points [N, 3] inside the oriented box."""
    local = (np.asarray(points) - box.center) @ np.asarray(box.rotation)
    return np.all(np.abs(local) <= np.asarray(box.size) / 2, axis=-1)
