"""Moving the splat's occluder edges to the photo's ('ours' occlusion, `labels.colour_refine`).

The depth test of `orchard.occlusion.rates` finds a fruit pixel occluded where the full splat's
depth lies in front of the fruit. A splat trained on half-resolution photos draws a leaf's edge
a pixel or two off, and a fruit is ~14 px across in the default orchard's photos, so a pixel's
shift of an edge moves the rate by ~10 points. The photo itself has the edge. Within
`colour_band_px` of the boundary between the depth test's visible and occluded pixels, a pixel
changes side when its colour says so:

  1. A colour model of the image, fitted on the depth test's confident pixels of all its
     fruits (no truth): fruit colours from the visible pixels farther than the band from any
     occluded pixel and off the silhouette's rim, occluder colours from the occluded pixels
     farther than the band from any visible one. Each is a histogram of `colour_bins`^3 RGB
     cells with one count added to every cell; the model is their log ratio per cell (the
     log-likelihood ratio of fruit against occluder).
  2. A visible pixel within the band of an occluded one turns occluded where the ratio is below
     -`colour_min_llr`; an occluded pixel within the band of a visible one turns visible where
     it is above `colour_min_llr`. Pixels within `colour_rim_px` of the silhouette's outline
     never turn occluded: there the silhouette (an ellipsoid in the fruit's box) and the true
     outline differ by about a pixel, and what shows past the fruit's edge is the background
     behind it, not an occluder in front.

Pixels away from the depth test's edges keep its answer: the photo cannot tell a leaf in front
from one behind the fruit's outline, nor one fruit from another. Images with fewer than
`colour_min_samples` confident pixels of either kind are left as the depth test gives them.

On the default orchard's splat (benchmarks/labels: 10 held-out photos, 523 labels, against
the truth of visibility.jsonl) it takes the ellipsoid's mae from 5.83 to 4.75 points and its
mean on truly unoccluded fruits from 2.99% to 2.08%; over all 4,731 photo labels of the build,
6.17 -> 5.20 and 3.22% -> 2.90% (README.md).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from gsplat_jax.io import scene as scene_io


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """[h, w] Euclidean distance (pixels) of every pixel to the nearest True pixel of mask
    [h, w] (0 on it; inf where mask has none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask)


def _colour_cells(rgb: np.ndarray, bins: int) -> np.ndarray:
    """[...] cell index in [0, bins^3) of uint8 RGB [..., 3]."""
    q = rgb.astype(np.int64) * bins // 256
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def refine(image: np.ndarray, sils: list, occluded: list, config) -> list:
    """The depth test's occluded masks moved to the image's colour edges (module docstring).

    Args:
      image: [H, W, 3] the labelled image, uint8 RGB or float in [0, 1].
      sils: F `orchard.occlusion.Silhouette`s or None (crops of the image).
      occluded: F masks [h, w] bool (or None) of the depth test, aligned with `sils`.
      config: colour_bins, colour_band_px, colour_min_llr, colour_rim_px, colour_min_samples.

    Returns:
      F masks [h, w] bool (or None), the refined occluded pixels.
    """
    image = scene_io.to_uint8(np.asarray(image))
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"colour refinement needs an [H, W, 3] RGB image, got {image.shape}")
    bins, band = int(config.colour_bins), float(config.colour_band_px)
    rim, min_llr = float(config.colour_rim_px), float(config.colour_min_llr)
    fruit = np.ones(bins**3)
    other = np.ones(bins**3)
    crops = []
    for s, occ in zip(sils, occluded, strict=True):
        if s is None or occ is None:
            crops.append(None)
            continue
        h, w = s.mask.shape
        cells = _colour_cells(image[s.y0 : s.y0 + h, s.x0 : s.x0 + w], bins)
        visible = s.mask & ~occ
        to_visible, to_occluded = _distance_to(visible), _distance_to(occ)
        # Distance to the outline: a pixel off the mask (the crop's edge counts as off it).
        to_outside = ndimage.distance_transform_edt(np.pad(s.mask, 1))[1:-1, 1:-1]
        np.add.at(fruit, cells[visible & (to_occluded > band) & (to_outside > rim + 0.5)], 1)
        np.add.at(other, cells[occ & (to_visible > band)], 1)
        crops.append((cells, visible, to_visible, to_occluded, to_outside))
    samples = int(config.colour_min_samples)
    if fruit.sum() - bins**3 < samples or other.sum() - bins**3 < samples:
        return list(occluded)
    llr = np.log(fruit / fruit.sum()) - np.log(other / other.sum())
    out = []
    for occ, crop in zip(occluded, crops, strict=True):
        if crop is None:
            out.append(occ)
            continue
        cells, visible, to_visible, to_occluded, to_outside = crop
        ratio = llr[cells]
        hide = visible & (to_occluded <= band) & (to_outside > rim) & (ratio < -min_llr)
        show = occ & (to_visible <= band) & (ratio > min_llr)
        out.append((occ | hide) & ~show)
    return out
