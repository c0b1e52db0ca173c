"""Tests of gsplat_jax.train_eval's file naming and depth encoding (its rendering and metrics
run in tests/test_train.py)."""

import json
import types

import numpy as np

from gsplat_jax import train_eval


def test_output_stems_keep_images_of_different_folders_apart():
    assert train_eval.output_stem("view_00.png") == "view_00"
    assert train_eval.output_stem("cam0/0001.jpg") == "cam0__0001"
    assert train_eval.output_stem("cam1/0001.jpg") == "cam1__0001"
    assert train_eval.output_stem("a.b/c.d.JPG") == "a.b__c.d"


def test_depth_png_is_millimetres_with_zero_for_no_depth():
    depth = np.array([[1.2345, np.inf], [np.nan, 70.0]])
    np.testing.assert_array_equal(train_eval.depth_to_png16(depth), [[1234, 0], [0, 65535]])


def test_no_held_out_views_give_null_metrics_not_nan(tmp_path):
    """test_every = 0 holds out nothing: psnr and ssim are None, so eval/metrics.json stays
    strict JSON (NaN is not JSON)."""
    scene = types.SimpleNamespace(test_indices=np.zeros(0, int), names=["a.png"])
    result = train_eval.evaluate(None, scene, None, str(tmp_path), (np.zeros((0, 3, 3)), []))
    assert result == dict(psnr=None, ssim=None, per_view={})
    assert json.loads(json.dumps(result, allow_nan=False)) == result
