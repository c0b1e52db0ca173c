"""Per-tree masking of original photos by depth (paper section 2.1.4, "Processing original
images").

A photo shows several trees; to keep the splits clean it becomes one image per tree, with the
pixels of everything else turned black. Two depth images are rendered with the photo's camera:
the full splat's and the tree's own splat's (the full splat cropped to the tree's box). A tree
pixel survives where the tree splat covers it (alpha >= `alpha_threshold`) and the full splat is
not nearer than the tree splat by more than `depth_tolerance_m` (something of another tree, or
outside the box, is in front). The paper compares the depths strictly; the depths of the two
renders (the build's `depth_mode`) differ by the blending of a few Gaussians at every edge, so
a small tolerance keeps the tree's own pixels. Images whose surviving pixels are under
`min_tree_fraction` of the image are dropped. The masked depth (tree depth on kept pixels, 0
elsewhere) is the image's depth.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import ml_collections
import numpy as np


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.depth_tolerance_m = 0.01
    c.alpha_threshold = 0.5
    c.min_tree_fraction = 0.05
    return c


@dataclasses.dataclass
class TreeImage:
    """One tree's masked copy of a photo: image [H, W, C] (black outside the mask), depth [H, W]
    (metres, 0 outside the mask), mask [H, W] bool, tree_fraction (mask.mean())."""

    tree: int
    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    tree_fraction: float


def _plane(a, name: str, shape=None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 2 or (shape is not None and a.shape != shape):
        raise ValueError(f"masking: {name} must be [H, W] (or [H, W, 1]) {shape}, got {a.shape}")
    return a


def mask_tree(image, full_depth, tree_depth, tree_alpha, config):
    """Masks one photo to one tree.

    Args:
      image: [H, W, C] photo (any dtype).
      full_depth: [H, W] depth of the full splat (metres; the build's depth_mode, 'SD' by
        default).
      tree_depth: [H, W] the same of the tree's splat; tree_alpha: [H, W] its alpha.
      config: `default_config()` fields (depth_tolerance_m, alpha_threshold).

    Returns:
      (masked image [H, W, C] with the other pixels 0, mask [H, W] bool, tree_fraction float).
    """
    image = np.asarray(image)
    shape = image.shape[:2]
    full = _plane(full_depth, "full_depth", shape).astype(np.float64)
    tree = _plane(tree_depth, "tree_depth", shape).astype(np.float64)
    alpha = _plane(tree_alpha, "tree_alpha", shape)
    covered = (alpha >= float(config.alpha_threshold)) & (tree > 0)
    in_front = full < tree - float(config.depth_tolerance_m)
    mask = covered & ~in_front
    masked = np.where(mask.reshape(shape + (1,) * (image.ndim - 2)), image, 0).astype(image.dtype)
    return masked, mask, float(mask.mean())


def split_by_tree(image, full_depth, tree_renders: Mapping, config) -> list[TreeImage]:
    """One masked image per tree present, dropping those under `config.min_tree_fraction`.

    Args:
      image: [H, W, C]; full_depth: [H, W] (see `mask_tree`).
      tree_renders: {tree id: (tree_depth [H, W], tree_alpha [H, W])}.

    Returns:
      TreeImage per kept tree, in the mapping's order.
    """
    out = []
    for tree, (depth, alpha) in tree_renders.items():
        masked, mask, fraction = mask_tree(image, full_depth, depth, alpha, config)
        if fraction < float(config.min_tree_fraction):
            continue
        depth = np.where(mask, _plane(depth, "tree_depth"), 0.0).astype(np.float32)
        out.append(TreeImage(int(tree), masked, depth, mask, fraction))
    return out
