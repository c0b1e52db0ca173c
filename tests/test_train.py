"""Tests of the 3DGS-MCMC trainer (gsplat_jax.train) on a tiny scene of known Gaussians.

The scene (tests/tiny_scene.py, built once per session): 10 PINHOLE views of 48 x 32 pixels on a
wavy ring around 300 random Gaussians, every 4th view held out (views 0, 4, 8), SfM points = the
Gaussian centres plus 2 cm of noise.
"""

import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import cv2
import jax
import numpy as np
import pycolmap
import pytest

from gsplat_jax import train
from gsplat_jax.io import SceneError
from gsplat_jax.io.ply import read_ply
from tests.tiny_scene import restore_final_state, train_config, write_colmap_model

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
FIT_STEPS = 150
FIT_PSNR_MIN = 24.0  # measured 27.4 dB (2-core CPU, 150 steps); 3.4 dB margin
RESUME_AT = 60  # a checkpoint step (checkpoint_every_steps = 30), between refines at 40 and 80


def _two_sizes(num_alive, cap_max, grow_rate):
    """A working-capacity rule for the tiny scene's 300 Gaussians (the real one never goes
    below 4096 slots): 320 slots, then 400 from the first growth (step 40, 300 -> 315 alive),
    so that a run pads its state once, before the checkpoint at step 60."""
    needed = int((1.0 + grow_rate) * num_alive) + 1
    return min(cap_max, 320 if needed <= 320 else 400)


@pytest.fixture(scope="module")
def fitted(tiny_scene, tmp_path_factory):
    """One 150-step run on the tiny scene, its state padded once: (config, workdir, result,
    seconds)."""
    config = train_config(tiny_scene.root, FIT_STEPS)
    workdir = tmp_path_factory.mktemp("fit")
    start = time.perf_counter()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(train, "working_capacity", _two_sizes)
        result = train.train_and_evaluate(config, str(workdir))
    return config, workdir, result, time.perf_counter() - start


def test_fit_reaches_psnr(fitted):
    """150 steps fit the held-out views of the tiny scene to >= 24 dB PSNR.

    Measured: 27.4 dB PSNR, 0.92 SSIM on the 3 held-out views, 300 -> 346 Gaussians (growth at
    steps 40, 80, 120). The run took ~30 s on the shared 2-core CPU when this was written and
    76 s in December 2026 (the fixture alone, the first step 16 s of compiling); the VM's speed
    varies. The SfM initialisation alone renders the training views at ~17 dB.
    """
    _, _, result, seconds = fitted
    assert result["psnr"] >= FIT_PSNR_MIN, result
    assert result["ssim"] >= 0.8, result
    assert result["steps"] == FIT_STEPS
    assert 300 < result["num_gaussians"] <= 2000  # MCMC growth ran, within cap_max
    assert seconds < 300


def test_outputs(fitted, tiny_scene):
    _, workdir, result, _ = fitted
    metrics = json.loads((workdir / "eval" / "metrics.json").read_text())
    for key in ("psnr", "ssim", "num_gaussians", "steps", "seconds_per_step"):
        assert key in metrics, key
    assert metrics["psnr"] == pytest.approx(result["psnr"])
    assert metrics["steps"] == FIT_STEPS and metrics["seconds_per_step"] > 0
    assert sorted(metrics["per_view"]) == ["view_00.png", "view_04.png", "view_08.png"]

    splat = read_ply(workdir / "splat.ply")
    assert splat.capacity == metrics["num_gaussians"] and bool(splat.alive.all())
    assert splat.sh.shape[1:] == (16, 3)  # the configured SH degree 3

    for stem in ("view_00", "view_04", "view_08"):
        side = cv2.imread(str(workdir / "eval" / "renders" / f"{stem}.png"))
        assert side.shape == (32, 2 * 48, 3)  # render | photo
        photo = cv2.imread(str(tiny_scene.root / "images" / f"{stem}.png"))
        np.testing.assert_array_equal(side[:, 48:], photo)
        depth = cv2.imread(str(workdir / "eval" / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (32, 48)
        # Millimetres: the Gaussians lie 3 m +- 0.7 m from every camera.
        assert np.count_nonzero(depth) > 100
        assert 2000 < np.median(depth[depth > 0]) < 3700
    assert sorted(os.listdir(workdir / "eval" / "renders")) == [
        "view_00.png", "view_04.png", "view_08.png"
    ]  # fmt: skip

    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(10, FIT_STEPS + 1, 10))
    assert {"splat/loss", "splat/psnr", "splat/num_alive"} <= set(rows[-1])
    assert rows[-1]["splat/loss"] < rows[0]["splat/loss"]


class _Interrupted(Exception):
    pass


def _interrupt_after_checkpoint(monkeypatch, stop_step: int) -> None:
    """Makes the trainer's checkpoint manager raise right after it has written `stop_step`,
    as if the process were killed there."""
    real = train.checkpoint_manager

    def manager(directory, config):
        m = real(directory, config)
        save = m.save

        def save_then_stop(step, *args, **kwargs):
            saved = save(step, *args, **kwargs)
            if step == stop_step:
                m.wait_until_finished()
                raise _Interrupted(step)
            return saved

        m.save = save_then_stop
        return m

    monkeypatch.setattr(train, "checkpoint_manager", manager)


def _leaves(state) -> dict:
    state = dataclasses.replace(state, key=jax.random.key_data(state.key))
    flat, _ = jax.tree_util.tree_flatten_with_path(state)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


@pytest.mark.slow  # ~55 s: two more training runs on the 2-core CPU
def test_resume_matches_one_run(fitted, tiny_scene, tmp_path, monkeypatch):
    """Training stopped at step 60 (right after its checkpoint) and resumed to 150 ends with
    bitwise the same state (Gaussians, Adam moments, MCMC state, RNG key) and the same PLY as
    the 150-step run without a stop, although the resumed run's step is compiled with another
    intersection buffer size. Both runs padded their state from 320 to 400 slots at step 40:
    the resumed one restores the 400 slots its checkpoint was saved with.

    The stop keeps max_steps = 150: a first run with max_steps = 60 would not match, because
    the means learning rate (and with it the MCMC noise) decays exponentially over max_steps
    (optim.means_schedule), so such a run follows another schedule from step 1.
    """
    config, fit_dir, _, _ = fitted
    workdir = tmp_path / "resumed"
    monkeypatch.setattr(train, "working_capacity", _two_sizes)
    with monkeypatch.context() as patch:
        _interrupt_after_checkpoint(patch, RESUME_AT)
        with pytest.raises(_Interrupted):
            train.train_and_evaluate(config, str(workdir))
    assert sorted(os.listdir(workdir / "checkpoints")) == ["30", "60"]
    assert not (workdir / "eval").exists() and not (workdir / "splat.ply").exists()

    # The resumed run also compiles its step with a larger intersection buffer than the
    # single run did (4096): the buffer size must not change any result.
    initial_capacity, capacities = train.initial_capacity, []

    def larger_capacity(*args):
        capacities.append(2 * initial_capacity(*args))
        return capacities[-1]

    monkeypatch.setattr(train, "initial_capacity", larger_capacity)
    result = train.train_and_evaluate(config, str(workdir))
    assert capacities == [8192]
    assert result["steps"] == FIT_STEPS
    resumed, single = restore_final_state(config, workdir), restore_final_state(config, fit_dir)
    assert int(resumed.step) == int(single.step) == FIT_STEPS
    assert resumed.alive.shape == single.alive.shape == (400,)
    a, b = _leaves(resumed), _leaves(single)
    assert a.keys() == b.keys()
    different = [k for k in a if not np.array_equal(a[k], b[k])]
    assert not different, different
    assert (workdir / "splat.ply").read_bytes() == (fit_dir / "splat.ply").read_bytes()
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(10, FIT_STEPS + 1, 10))  # appended, no repeat


# ---- Bad inputs: each fails while loading, before anything trains or is written. ----


def _copy_scene(tiny_scene, dest: pathlib.Path) -> pathlib.Path:
    shutil.copytree(tiny_scene.root / "images", dest / "images")
    shutil.copytree(tiny_scene.root / "sparse", dest / "sparse")
    return dest


def _missing_image(root):
    (root / "images" / "view_03.png").unlink()
    return root / "images" / "view_03.png", "missing"


def _empty_model(root):
    model = root / "sparse" / "0"
    shutil.rmtree(model)
    model.mkdir()
    pycolmap.Reconstruction().write(str(model))
    return model, "empty COLMAP model"


def _model_without_images(root, tiny_scene):
    model = root / "sparse" / "0"
    shutil.rmtree(model)
    write_colmap_model(model, (), (), tiny_scene.K, tiny_scene.points, tiny_scene.colors)
    return model, "no registered images"


def _unknown_image(root):
    shutil.copy(root / "images" / "view_01.png", root / "images" / "stranger.png")
    return "stranger.png", "does not know"


def _non_image_file(root):
    (root / "images" / "notes.txt").write_text("not a photo")
    return "notes.txt", "not image files"


def _registered_non_image(root):
    (root / "images" / "view_05.png").write_text("not a photo")
    return root / "images" / "view_05.png", "not an image file"


def _undecodable_image(root):
    path = root / "images" / "view_06.png"
    path.write_bytes(path.read_bytes()[:40])  # header intact, pixels cut
    return path, "cannot decode"


def _missing_data_dir(root):
    shutil.rmtree(root)
    return root, "data folder does not exist"


BAD_INPUTS = {
    "missing_image": _missing_image,
    "empty_model": _empty_model,
    "model_without_images": _model_without_images,
    "unknown_image": _unknown_image,
    "non_image_file": _non_image_file,
    "registered_non_image": _registered_non_image,
    "undecodable_image": _undecodable_image,
    "missing_data_dir": _missing_data_dir,
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_fails_before_training(case, tiny_scene, tmp_path, monkeypatch):
    root = _copy_scene(tiny_scene, tmp_path / "data")
    spoil = BAD_INPUTS[case]
    args = (root, tiny_scene) if case == "model_without_images" else (root,)
    culprit, message = spoil(*args)

    def no_training(*args, **kwargs):
        raise AssertionError("a training step was built despite bad input")

    monkeypatch.setattr(train, "make_train_step", no_training)
    workdir = tmp_path / "work"
    with pytest.raises(SceneError, match=message) as error:
        train.train_and_evaluate(train_config(root, 2), str(workdir))
    assert str(culprit) in str(error.value)
    assert os.listdir(workdir) == []  # no checkpoints/, metrics.jsonl, eval/ or splat.ply


def test_empty_data_path_is_named(tmp_path):
    with pytest.raises(SceneError, match="config.data is empty"):
        train.train_and_evaluate(train_config(""), str(tmp_path / "work"))


# ---- The binary. ----


def _binary(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", "experiments.train_splat", *args],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_binary_smoke(tiny_scene, tmp_path):
    workdir = tmp_path / "work"
    proc = _binary(
        "--config=configs/train_splat.py:smoke", f"--workdir={workdir}",
        f"--config.data={tiny_scene.root}", "--config.test_every=4", "--config.max_steps=10",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((workdir / "eval" / "metrics.json").read_text())
    assert metrics["steps"] == 10 and np.isfinite(metrics["psnr"])
    assert read_ply(workdir / "splat.ply").capacity == metrics["num_gaussians"]
    assert sorted(os.listdir(workdir / "checkpoints")) == ["10"]
    assert len(os.listdir(workdir / "eval" / "depth")) == 3
    assert os.listdir(workdir / "jax_cache")  # experiments.compile_cache kept its programs


def test_binary_refuses_extra_arguments(tiny_scene, tmp_path):
    workdir = tmp_path / "work"
    proc = _binary(
        "--config=configs/train_splat.py:smoke", f"--workdir={workdir}",
        f"--config.data={tiny_scene.root}", "surplus",
    )  # fmt: skip
    assert proc.returncode != 0
    assert "unexpected arguments" in proc.stderr and "surplus" in proc.stderr
    assert not workdir.exists()


def test_init_modes(tiny_scene):
    """'sfm' puts one Gaussian on each SfM point, 'random' init_num_points in the camera
    bounds, 'sfm+random' both (the SfM ones first, with their colours)."""
    import jax

    from gsplat_jax.gaussians import Gaussians
    from gsplat_jax.io import scene_extent

    counts = {}
    for mode in train.INIT_MODES:
        config = train_config(tiny_scene.root, init=mode, init_num_points=50)
        scene = train.load_scene(config)
        g: Gaussians = train.init_gaussians(config, scene, scene_extent(scene), jax.random.key(0))
        counts[mode] = int(g.num_alive)
        if mode != "random":
            np.testing.assert_allclose(np.asarray(g.means[:300]), scene.points, atol=1e-6)
    assert counts == {"sfm": 300, "random": 50, "sfm+random": 350}
    with pytest.raises(ValueError, match="config.init must be one of"):
        config = train_config(tiny_scene.root, init="mesh")
        train.init_gaussians(config, train.load_scene(config), 1.0, jax.random.key(0))


def test_sh_mask_raises_the_degree_every_interval():
    """Degree d has (d + 1)^2 bases: 1 until step 1,000, 4 from it, all 16 from 3,000 on."""
    counts = [int(train.sh_mask(s, 1000, 3, 16).sum()) for s in (0, 999, 1000, 2500, 3000, 5000)]
    assert counts == [1, 1, 4, 9, 16, 16]
    np.testing.assert_array_equal(train.sh_mask(1000, 1000, 3, 16)[:5], [1, 1, 1, 1, 0])
    assert int(train.sh_mask(10, 0, 1, 4).sum()) == 4  # interval 0: the top degree at once
