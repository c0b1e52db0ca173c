"""Tests of camera pose refinement (gsplat_jax.pose_refine) and of the trainer using it."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gsplat_jax import pose_refine, train
from gsplat_jax.io import load_colmap
from tests.tiny_scene import FOCAL, restore_final_state, train_config, write_colmap_model


def _hat(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def test_so3_exp_at_zero():
    np.testing.assert_array_equal(pose_refine.so3_exp(jnp.zeros(3)), np.eye(3))
    jac = np.asarray(jax.jacobian(pose_refine.so3_exp)(jnp.zeros(3)))  # [3, 3, 3]
    assert np.all(np.isfinite(jac))
    for k in range(3):  # d exp(omega) / d omega_k at 0 is the generator hat(e_k)
        np.testing.assert_allclose(jac[..., k], _hat(np.eye(3)[k]), atol=1e-7)
    grad = jax.grad(lambda w: jnp.sum(pose_refine.so3_exp(w) ** 3))(jnp.zeros(3))
    assert np.all(np.isfinite(grad))


def _vectors():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    norms = np.concatenate([rng.uniform(0.0, 3.1, 30), [1e-8, 1e-6, 1e-5, 1e-4, 1e-3, 0.01]])
    return np.concatenate([axes[: len(norms)] * norms[:, None], rng.normal(size=(4, 3))])


def test_so3_exp_matches_scipy_and_is_orthonormal():
    for omega in _vectors():
        rot = np.asarray(pose_refine.so3_exp(jnp.asarray(omega, jnp.float32)), np.float64)
        np.testing.assert_allclose(rot, Rotation.from_rotvec(omega).as_matrix(), atol=2e-6)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=2e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=2e-6)


def test_so3_exp_gradient_is_continuous_at_the_taylor_switch():
    """The Taylor branch (|omega|^2 < 1e-8, |omega| < 1e-4) and Rodrigues agree, in value and
    gradient, with float64 central differences of scipy's rotation on both sides."""
    weights = np.arange(9.0).reshape(3, 3)

    def loss(w):
        return jnp.sum(pose_refine.so3_exp(w) * jnp.asarray(weights, jnp.float32))

    def reference_grad(w, h=1e-7):
        f = lambda v: np.sum(Rotation.from_rotvec(v).as_matrix() * weights)  # noqa: E731
        return np.array([(f(w + h * e) - f(w - h * e)) / (2 * h) for e in np.eye(3)])

    axis = np.array([0.6, -0.48, 0.64])
    grads = {}
    for scale in (0.99e-4, 1.01e-4, 0.0):
        w = scale * axis
        got = np.asarray(jax.grad(loss)(jnp.asarray(w, jnp.float32)), np.float64)
        np.testing.assert_allclose(got, reference_grad(w), atol=2e-5)
        grads[scale] = got
    np.testing.assert_allclose(grads[0.99e-4], grads[1.01e-4], atol=2e-5)


def test_apply_correction():
    rng = np.random.default_rng(1)
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    pose[:3, 3] = rng.normal(size=3)
    np.testing.assert_array_equal(pose_refine.apply_correction(pose, jnp.zeros(6)), pose)
    correction = np.float32([0.1, -0.2, 0.05, 0.3, 0.0, -0.1])
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(correction[:3]).as_matrix()
    delta[:3, 3] = correction[3:]
    np.testing.assert_allclose(
        pose_refine.apply_correction(jnp.asarray(pose), jnp.asarray(correction)),
        delta @ pose,
        atol=1e-5,
    )
    zeros = pose_refine.init_corrections(7)
    assert zeros.shape == (7, 6) and zeros.dtype == jnp.float32 and not np.any(zeros)


# ---- Pose refinement in training: one training camera of the tiny scene is off. ----

BAD_VIEW = 3  # a training view (views 0, 4, 8 are held out)


def _reprojection_error(points, pose, true_pose) -> float:
    """Mean pixel distance between the points projected with `pose` and with `true_pose`."""

    def project(p):
        x = points @ p[:3, :3].T + p[:3, 3]
        return FOCAL * x[:, :2] / x[:, 2:]

    return float(np.mean(np.linalg.norm(project(pose) - project(true_pose), axis=1)))


def _rotation_error(pose, true_pose) -> float:
    return float(
        np.linalg.norm(Rotation.from_matrix(pose[:3, :3] @ true_pose[:3, :3].T).as_rotvec())
    )


@pytest.mark.slow  # ~40 s: a 2-core CPU training run
def test_training_refines_a_perturbed_camera(tiny_scene, tmp_path):
    """View 3's pose is off by 0.027 rad and 4 cm in the model (1.41 px mean reprojection error
    of the true Gaussian centres); 150 steps with pose refinement (pose_lr 1e-3) bring it to
    0.11 px, like the unperturbed training views (0.09-0.19 px; they drift a little too), and its
    rotation error to 0.0095 rad (measured). The held-out views are evaluated with their
    unrefined poses: 27.5 dB measured."""
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec([0.02, -0.015, 0.01]).as_matrix()
    delta[:3, 3] = [0.03, -0.02, 0.02]
    poses = tiny_scene.poses.copy()
    poses[BAD_VIEW] = delta @ poses[BAD_VIEW]
    root = tmp_path / "data"
    shutil.copytree(tiny_scene.root / "images", root / "images")
    write_colmap_model(
        root / "sparse" / "0", tiny_scene.names, poses, tiny_scene.K, tiny_scene.points,
        tiny_scene.colors,
    )  # fmt: skip

    config = train_config(root, 150, pose_refine=True, pose_lr=1e-3)
    result = train.train_and_evaluate(config, str(tmp_path / "work"))
    assert result["psnr"] >= 24.0, result
    state = restore_final_state(config, tmp_path / "work")
    scene = load_colmap(root, test_every=config.test_every)
    train_views = [int(i) for i in scene.train_indices]
    assert state.corrections.shape == (len(train_views), 6)  # training cameras only

    points = tiny_scene.means
    errors = {}
    for row, view in enumerate(train_views):
        refined = pose_refine.apply_correction(
            jnp.asarray(scene.cam_from_world[view]), state.corrections[row]
        )
        errors[view] = _reprojection_error(
            points, np.asarray(refined, np.float64), tiny_scene.poses[view]
        )
        if view == BAD_VIEW:
            rotation_after = _rotation_error(
                np.asarray(refined, np.float64), tiny_scene.poses[view]
            )
    before = _reprojection_error(points, poses[BAD_VIEW], tiny_scene.poses[BAD_VIEW])
    assert before > 1.0
    assert errors[BAD_VIEW] < min(0.5, 0.35 * before), errors
    assert max(errors.values()) < 0.5, errors  # the others stay put
    rotation_before = _rotation_error(poses[BAD_VIEW], tiny_scene.poses[BAD_VIEW])
    assert rotation_after < 0.7 * rotation_before, (rotation_before, rotation_after)
