"""The photo's colours moving the depth test's occluder edges (`orchard.colour_refine`), on a
hand-drawn image: a red fruit disc, a green leaf across its left side, blue sky around, and a
splat depth whose leaf edge lies off the photo's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from orchard import colour_refine, occlusion

SIZE = 40
CENTER, RADIUS = (20.0, 20.0), 12.0
LEAF_EDGE = 14  # the photo's leaf covers the columns x < 14 unless a test says otherwise
RED, GREEN, SKY = (200, 30, 30), (40, 120, 40), (120, 160, 230)


def _config(**kw):
    c = occlusion.default_config()
    c.update(kw)
    return c


def _disc(radius: float = RADIUS) -> np.ndarray:
    """[SIZE, SIZE] the pixels whose centres lie within `radius` of the fruit's centre."""
    rows, cols = np.mgrid[:SIZE, :SIZE] + 0.5
    return (cols - CENTER[0]) ** 2 + (rows - CENTER[1]) ** 2 <= radius**2


def _photo(leaf_edge: int = LEAF_EDGE) -> np.ndarray:
    img = np.empty((SIZE, SIZE, 3), np.uint8)
    img[:] = SKY
    img[_disc()] = RED
    img[:, :leaf_edge][_disc()[:, :leaf_edge]] = GREEN  # the leaf in front of the fruit
    return img


def _silhouette(pad: int = 0) -> occlusion.Silhouette:
    """The fruit's silhouette (the disc grown by `pad` pixels) as a crop at (5, 5), at 1 m."""
    mask = _disc(RADIUS + pad)[5:35, 5:35]
    return occlusion.Silhouette(5, 5, mask, np.where(mask, 1.0, np.inf))


def _scene(splat_edge: int, image=True, leaf_edge: int = LEAF_EDGE) -> occlusion.SceneDepth:
    """The splat's depth: its leaf at 0.5 m over the columns x < splat_edge, nothing else."""
    depth = np.full((SIZE, SIZE), np.inf, np.float32)
    depth[:, :splat_edge] = 0.5
    return occlusion.SceneDepth(
        depth, np.ones((SIZE, SIZE), np.float32), image=_photo(leaf_edge) if image else None
    )


def _columns() -> np.ndarray:
    """[30, 30] the image column of each pixel of the silhouettes' crop."""
    return np.arange(5, 35)[None, :].repeat(30, 0)


def test_a_leaf_drawn_too_wide_is_cut_back_to_the_photo_edge():
    sil = _silhouette()
    (depth_only,), *_ = occlusion.rates([sil], _scene(17, image=False), _config())
    (occ,), _, _, (occluded,) = occlusion.rates([sil], _scene(17), _config())
    truth = (sil.mask & (_columns() < LEAF_EDGE)).sum() / sil.mask.sum()
    assert depth_only > truth + 0.05
    # Columns 15-16 lie within the band (2 px) of a visible pixel and show the fruit's red;
    # column 14, 3 px from column 17, keeps the depth test's answer.
    expected = sil.mask & (_columns() < LEAF_EDGE + 1)
    np.testing.assert_array_equal(occluded, expected)
    assert occ == pytest.approx(expected.sum() / sil.mask.sum())


def test_a_leaf_drawn_too_narrow_grows_to_the_photo_edge_but_not_over_the_rim():
    sil = _silhouette()
    scene = _scene(16, leaf_edge=18)
    (occ,), _, _, (occluded,) = occlusion.rates([sil], scene, _config())
    # The leaf's green columns 16-17 turn occluded, except on the outline's rim (the pixels
    # with a 4-neighbour off the silhouette: within 1 px of outside).
    cross = ndimage.generate_binary_structure(2, 1)
    rim = sil.mask & ~ndimage.binary_erosion(sil.mask, cross)
    cols = _columns()
    expected = sil.mask & ((cols < 16) | ((cols < 18) & ~rim))
    assert (expected != (sil.mask & (cols < 16))).sum() >= 6  # the test moves pixels
    np.testing.assert_array_equal(occluded, expected)
    truth = (sil.mask & (cols < 18)).sum() / sil.mask.sum()
    (depth_only,), *_ = occlusion.rates([sil], _scene(16, image=False), _config())
    assert abs(occ - truth) < abs(depth_only - truth)


def test_background_past_the_outline_is_not_an_occluder():
    # A silhouette 2 px larger than the fruit: its outer ring shows sky, not the fruit, but the
    # splat has nothing in front there, so it stays visible (the depth test's answer).
    sil = _silhouette(pad=2)
    (occ,), _, _, (occluded,) = occlusion.rates([sil], _scene(14), _config())
    (depth_only,), _, _, (occluded_depth,) = occlusion.rates(
        [sil], _scene(14, image=False), _config()
    )
    right = _columns() >= 20
    np.testing.assert_array_equal(occluded[right], occluded_depth[right])
    assert not occluded[right].any()


@pytest.mark.parametrize(
    "change", [dict(colour_refine=False), dict(method="paper"), dict(colour_min_samples=10_000)]
)
def test_refinement_off_leaves_the_depth_test(change):
    sil = _silhouette()
    (expected,), *_ = occlusion.rates([sil], _scene(17, image=False), _config())
    (occ,), *_ = occlusion.rates([sil], _scene(17), _config(**change))
    assert occ == expected


def test_float_images_and_missing_silhouettes():
    sil = _silhouette()
    scene = _scene(17)
    (as_uint8,), *_ = occlusion.rates([sil], scene, _config())
    scene.image = scene.image.astype(np.float32) / 255.0
    occ, *_ = occlusion.rates([None, sil], scene, _config())
    assert np.isnan(occ[0]) and occ[1] == as_uint8
    with pytest.raises(ValueError, match="RGB image"):
        colour_refine.refine(np.zeros((SIZE, SIZE)), [sil], [sil.mask], _config())
