"""Per-tree masking by depth (`orchard.masking`) on hand-built depth images."""

from __future__ import annotations

import numpy as np
import pytest

from orchard import masking


def _case():
    """A 4 x 6 photo. Tree A covers columns 0-3 at 2 m; tree B covers columns 3-5 at 1.5 m in
    front (column 3 is B over A); row 3 of column 0 is a leaf of another tree at 1 m in front of
    A; tree A's splat is faint (alpha 0.3) at (0, 2)."""
    image = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3) + 1
    a_depth = np.zeros((4, 6))
    a_depth[:, :4] = 2.0
    a_alpha = (a_depth > 0).astype(np.float32)
    a_alpha[0, 2] = 0.3
    b_depth = np.zeros((4, 6))
    b_depth[:, 3:] = 1.5
    b_alpha = (b_depth > 0).astype(np.float32)
    full = np.where(b_depth > 0, 1.5, a_depth)
    full[3, 0] = 1.0
    full[1, 1] = 2.0 - 0.005  # within the tolerance: a blend at an edge, kept
    return image, full, (a_depth, a_alpha), (b_depth, b_alpha)


def test_mask_tree_hides_what_is_in_front_and_what_the_tree_does_not_cover():
    image, full, (a_depth, a_alpha), (b_depth, b_alpha) = _case()
    config = masking.default_config()
    masked, mask, fraction = masking.mask_tree(image, full, a_depth, a_alpha, config)
    expected = np.zeros((4, 6), bool)
    expected[:, :3] = True  # column 3 is hidden by tree B
    expected[3, 0] = False  # the leaf in front
    expected[0, 2] = False  # faint coverage
    np.testing.assert_array_equal(mask, expected)
    assert fraction == pytest.approx(expected.mean())
    np.testing.assert_array_equal(masked[mask], image[mask])
    assert np.all(masked[~mask] == 0) and masked.dtype == image.dtype
    _, mask_b, _ = masking.mask_tree(image, full, b_depth[..., None], b_alpha, config)
    np.testing.assert_array_equal(mask_b, b_depth > 0)
    # A strict comparison (the paper's) also drops the blended edge pixel.
    config.depth_tolerance_m = 0.0
    _, strict, _ = masking.mask_tree(image, full, a_depth, a_alpha, config)
    np.testing.assert_array_equal(strict, expected & ~(np.arange(24).reshape(4, 6) == 7))


def test_split_by_tree_keeps_trees_above_the_minimum_fraction():
    image, full, a, b = _case()
    tiny_depth = np.zeros((4, 6))
    tiny_depth[0, 5] = 3.0  # one pixel, and behind tree B: nothing survives
    config = masking.default_config()
    out = masking.split_by_tree(image, full, {0: a, 1: b, 7: (tiny_depth, tiny_depth > 0)}, config)
    assert [t.tree for t in out] == [0, 1]
    assert out[1].tree_fraction == pytest.approx(12 / 24)
    np.testing.assert_array_equal(out[0].depth, np.where(out[0].mask, 2.0, 0.0))
    config.min_tree_fraction = 0.6
    assert masking.split_by_tree(image, full, {0: a, 1: b}, config) == []
    with pytest.raises(ValueError, match="full_depth"):
        masking.mask_tree(image, full[:3], *a, masking.default_config())
