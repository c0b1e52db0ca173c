"""The annotator simulator: manual 3D annotations made from the truth, as a person would.

In the paper (section 2.3.1) a person crops each fruit out of the splat's dense point cloud
"from multiple viewpoints until only points belonging to the fruit remained", then clicks the
point at the centre of the calyx. `simulate_annotations` does the same with the synthetic
orchard's exact truth: it keeps the cloud points within `tolerance_m` of the true fruit surface
(distance to a dense sampling of the fruit's mesh, annotations.json 'mesh'), and snaps the true
calyx to the nearest kept point. Fruits with fewer than `min_points` kept points are skipped
(a person would not find them in the cloud); their ids and reasons are recorded.

The rest of the pipeline only ever sees the resulting FruitClouds, never the truth.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib

import numpy as np
from scipy.spatial import cKDTree

from gsplat_jax.pointcloud import PointCloud
from orchard.annotations import FruitAnnotation, FruitCloud


@dataclasses.dataclass(frozen=True)
class AnnotatorConfig:
    """tolerance_m: max distance of a kept point from the true surface; min_points: fewer kept
    points skip the fruit; mesh_spacing_m: spacing of the surface samples that stand in for the
    mesh (its distance error is about half of it); seed: of those samples."""

    tolerance_m: float = 0.005
    min_points: int = 50
    mesh_spacing_m: float = 0.0005
    seed: int = 0


def mesh_samples(mesh_path, spacing_m: float, seed: int = 0) -> np.ndarray:
    """[S, 3] points uniform on a mesh file's surface (trimesh), about one per spacing^2, its
    vertices included."""
    import trimesh

    mesh = trimesh.load(mesh_path, process=False, force="mesh")
    count = max(int(np.ceil(mesh.area / spacing_m**2)), 1000)
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.concatenate([np.asarray(pts), np.asarray(mesh.vertices)])


def annotate_fruit(
    cloud: PointCloud, cloud_tree: cKDTree, fruit: FruitAnnotation, surface: np.ndarray,
    config: AnnotatorConfig,
) -> FruitCloud | str:  # fmt: skip
    """One fruit's annotation from the cloud (and a KD-tree of its points) and surface samples
    [S, 3] of its true mesh; or the reason it was skipped."""
    reach = float(np.linalg.norm(surface - fruit.center, axis=-1).max()) + config.tolerance_m
    near = np.asarray(cloud_tree.query_ball_point(fruit.center, reach), np.int64)
    if len(near):
        dist, _ = cKDTree(surface).query(cloud.points[near], distance_upper_bound=1.0)
        near = np.sort(near[dist <= config.tolerance_m])
    if len(near) < config.min_points:
        return f"{len(near)} points within {config.tolerance_m * 1000:.1f} mm of its surface"
    pts = cloud.points[near]
    calyx = pts[int(np.argmin(np.linalg.norm(pts - fruit.calyx, axis=-1)))]
    return FruitCloud(
        id=int(fruit.id),
        tree=int(fruit.tree),
        points=pts,
        calyx=calyx.astype(np.float64),
        colors=cloud.colors[near],
        gaussian_ids=cloud.gaussian_ids[near],
    )


def simulate_annotations(
    cloud: PointCloud,
    truth_fruits: list[FruitAnnotation],
    orchard_dir,
    config: AnnotatorConfig | None = None,
    skipped: dict | None = None,
) -> list[FruitCloud]:
    """Annotations of every truth fruit the cloud shows (module docstring).

    Args:
      cloud: the dense point cloud of the splat (trained or mesh_splat), world frame.
      truth_fruits: orchard.annotations.read_annotations(orchard_dir / 'annotations.json').
      orchard_dir: folder the fruits' 'mesh' paths are relative to.
      config: AnnotatorConfig (default values if None).
      skipped: if given, filled with {fruit id: reason} for the fruits left out.

    Returns:
      FruitClouds in the order of truth_fruits, skipped ones left out.
    """
    config = config or AnnotatorConfig()
    orchard_dir = pathlib.Path(orchard_dir)
    tree = cKDTree(cloud.points)
    out = []
    for fruit in truth_fruits:
        if fruit.mesh is None:
            raise ValueError(f"fruit {fruit.id}: the truth has no mesh to annotate it from")
        path = orchard_dir / fruit.mesh
        if not path.exists():
            raise ValueError(f"fruit {fruit.id}: mesh file {path} not found")
        surface = mesh_samples(path, config.mesh_spacing_m, config.seed + int(fruit.id))
        result = annotate_fruit(cloud, tree, fruit, surface, config)
        if isinstance(result, str):
            logging.info("annotator: fruit %d skipped: %s", fruit.id, result)
            if skipped is not None:
                skipped[int(fruit.id)] = result
        else:
            out.append(result)
    return out
