"""Per-tree splats and clouds: the scene's Gaussians or points cut by the trees.json boxes.

The paper crops the reconstruction of the row into one splat per tree (for per-tree masking and
the novel views around each tree). A Gaussian belongs to a tree when its centre is inside the
tree's oriented box; boxes may overlap, so a Gaussian can belong to two trees.

  OUTDIR/tree_ID.ply   Inria-format Gaussian PLY of tree ID (gsplat_jax.io.ply)
"""

from __future__ import annotations

import pathlib

from gsplat_jax import pointcloud
from gsplat_jax.gaussians import Gaussians
from gsplat_jax.io import ply
from gsplat_jax.pointcloud import PointCloud
from orchard.annotations import TreeBox


def tree_gaussians(gaussians: Gaussians, tree: TreeBox, keep_capacity: bool = False) -> Gaussians:
    """The Gaussians of one tree (see gsplat_jax.pointcloud.crop_gaussians for keep_capacity)."""
    return pointcloud.crop_gaussians(
        gaussians, tree.center, tree.size, tree.rotation, keep_capacity=keep_capacity
    )


def write_tree_splats(
    gaussians: Gaussians, trees: list[TreeBox], outdir
) -> dict[int, pathlib.Path]:
    """Writes OUTDIR/tree_ID.ply for every tree (atomically, file by file).

    Returns:
      {tree id: path}.

    Raises:
      ValueError: a tree whose box holds no Gaussian (a wrong box or frame).
    """
    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for tree in trees:
        part = tree_gaussians(gaussians, tree)
        if part.capacity == 0:
            raise ValueError(f"tree {tree.id}: its box holds no Gaussian centre")
        path = outdir / f"tree_{int(tree.id):04d}.ply"
        ply.write_ply(path, part)
        paths[int(tree.id)] = path
    return paths


def tree_clouds(cloud: PointCloud, trees: list[TreeBox]) -> dict[int, PointCloud]:
    """{tree id: the points of `cloud` inside the tree's box}."""
    return {int(t.id): pointcloud.crop_points(cloud, t.center, t.size, t.rotation) for t in trees}
