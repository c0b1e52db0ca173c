"""Tests of orchard.synthetic_sfm's alignment: Umeyama's similarity and the pose errors (its
SfM run itself is tests/test_synthetic_capture.py's slow test)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from orchard.synthetic_sfm import pose_errors, umeyama


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    rot = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    dst = 2.5 * src @ rot.T + [1.0, -2.0, 0.5]
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-12)
    # A reflection in the data still gives a rotation (det +1).
    _, r, _ = umeyama(src, src * [1, 1, -1])
    assert np.linalg.det(r) == pytest.approx(1.0)


def _pose(rot, centre):
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = rot, -rot @ centre
    return p


def _poses(turn0=False, move1=False):
    """Six true poses and their estimates in a world scaled by 0.5, rotated and shifted; camera
    0 turned by 3 degrees and camera 1 moved by 2 cm if asked."""
    rng = np.random.default_rng(1)
    truth, est = {}, {}
    g_rot, g_s, g_t = Rotation.from_rotvec([0.2, 0.4, -0.3]).as_matrix(), 0.5, np.array([3, 1, 2])
    for i in range(6):
        rot = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        centre = rng.normal(size=3) * 2
        truth[f"im{i}"] = _pose(rot, centre)
        if i == 0 and turn0:
            rot = (
                Rotation.from_rotvec(np.radians(3.0) * np.array([0.0, 0.6, 0.8])).as_matrix() @ rot
            )
        if i == 1 and move1:
            centre = centre + [0.02, 0.0, 0.0]
        # The estimate's world: x_est = g_s g_rot x_true + g_t; its camera rotation R g_rot^T.
        est[f"im{i}"] = _pose(rot @ g_rot.T, g_s * g_rot @ centre + g_t)
    return est, truth


def test_pose_errors_of_known_perturbations_in_another_frame():
    """The errors come back in the true frame: a camera turned by 3 degrees reads 3 degrees
    (the centres, exact, fix the alignment), one moved by 2 cm most of the 2 cm (the move pulls
    the least-squares alignment a little), the others ~0."""
    out = pose_errors(*_poses(turn0=True))
    rot_err, pos_err = np.asarray(out["rotation_error_deg"]), np.asarray(out["position_error_m"])
    assert out["aligned"] == 6 and out["scale"] == pytest.approx(2.0)
    assert rot_err[0] == pytest.approx(3.0, abs=1e-6) and np.all(rot_err[1:] < 1e-5)
    assert np.all(pos_err < 1e-9)
    out = pose_errors(*_poses(move1=True))
    rot_err, pos_err = np.asarray(out["rotation_error_deg"]), np.asarray(out["position_error_m"])
    assert 0.015 < pos_err[1] < 0.021 and np.all(np.delete(pos_err, 1) < 0.006)
    assert np.all(rot_err < 0.5)
    assert pose_errors({"a": np.eye(4)}, {"a": np.eye(4)})["aligned"] == 1
