"""Tests of freshnet_jax.train: wiring, resume, the vmapped sweep and data parallelism.

A tiny RGB-D dataset of spheres ("fruits") in front of a wall is written through
orchard.dataset.DatasetWriter; the training config is configs/train_freshnet.py:smoke.
"""

import json
import os
import subprocess
import sys

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import train_freshnet
from freshnet_jax import metrics, model, postprocess, train
from freshnet_jax.geometry import box_truncation, pitch_yaw_from_axis, rotation_from_axis
from freshnet_jax.train_state import (
    TrainState,
    make_optimizer,
    read_checkpoint,
    restore_best_variables,
    sweep_members,
    update_best,
    with_image_branch,
)
from orchard.dataset import DatasetWriter, Labels, read_dataset

REQUIRED = (
    "f1", "neutral_f1", "precision", "recall", "position_error_mm", "angle_error_deg",
    "angle_error_median_deg", "pitch_error_deg", "yaw_error_deg", "zero_axis_angle_error_deg",
    "constant_axis_angle_error_deg", "angle_error_calyx_visible_median_deg",
)  # fmt: skip
W, H, F = 64, 48, 56.0
RADIUS = 0.04


def _render_sample(rng):
    """One image of 2-3 spheres before a wall at 1.5 m: (rgb, depth, K, labels)."""
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    rays = np.stack([(u - W / 2) / F, (v - H / 2) / F, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    depth = 1.5 / rays[..., 2]
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[...] = (40, 120, 40)
    rows = []
    n = int(rng.integers(2, 4))
    for i in range(n):
        z = rng.uniform(0.6, 1.0)
        c = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z])
        b = rays @ c
        disc = b**2 - (c @ c - RADIUS**2)
        hit = disc > 0
        t = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        closer = hit & (t * rays[..., 2] < depth * rays[..., 2])
        depth = np.where(closer, t, depth)
        rgb[closer] = (200, 30 + 40 * i, 30)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        pitch, yaw = pitch_yaw_from_axis(axis)
        calyx = c + RADIUS * axis
        uv = (K @ calyx)[:2] / calyx[2]
        px = int(hit.sum())
        ys, xs = np.nonzero(hit)
        rotation = rotation_from_axis(axis)
        cut = box_truncation(c[None], np.full((1, 3), 2 * RADIUS), rotation[None], K, W, H)
        rows.append(dict(
            fruit_id=i, tree=0, bbox2d=[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1],
            center=c.tolist(), size=[2 * RADIUS] * 3, rotation=rotation.tolist(),
            axis=axis.tolist(), pitch=float(pitch), yaw=float(yaw), calyx_uv=uv.tolist(),
            calyx_visible=bool(axis @ c < 0), occlusion=float(rng.choice([0.0, 0.3, 0.9])),
            fruit_px=px, truncation=float(cut[0]),
        ))  # fmt: skip
    z_depth = depth * rays[..., 2]
    return rgb, z_depth, K, rows


def write_sphere_dataset(path, counts=(("train", 8), ("val", 4), ("test", 4)), seed=0):
    """A dataset of `counts` samples per split (trees 1, 2, 3), spheres as fruits."""
    rng = np.random.default_rng(seed)
    trees = {split: [t + 1] for t, (split, _) in enumerate(counts)}
    with DatasetWriter(path, "spheres", "rendered", dict(seed=seed), trees) as w:
        for split, n in counts:
            for i in range(n):
                rgb, depth, K, rows = _render_sample(rng)
                tree = trees[split][0]
                for r in rows:
                    r["tree"] = tree
                w.add(f"{split}{i}", split, tree, "rendered", rgb, depth, K, np.eye(4),
                      Labels.from_json(rows))  # fmt: skip
    return path


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    """A persistent compilation cache for this module: every run jits fresh closures of the
    same programs, which the cache then compiles once."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    path = str(tmp_path_factory.mktemp("jax_cache"))
    old_dir = jax.config.jax_compilation_cache_dir
    old_min = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    cc.set_cache_dir(path)
    yield path
    jax.config.update("jax_compilation_cache_dir", old_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)
    cc.reset_cache()


@pytest.fixture(scope="module")
def sphere_dataset(tmp_path_factory):
    return str(write_sphere_dataset(tmp_path_factory.mktemp("spheres") / "ds"))


def smoke_config(dataset, **overrides):
    c = train_freshnet.get_config("smoke")
    c.dataset = dataset
    c.update(overrides)
    return c


def _params(workdir):
    """The final parameters of every member, flattened to {path: array} (numpy)."""
    _, raw = read_checkpoint(workdir)
    leaves = jax.tree_util.tree_leaves_with_path(raw["variables"])
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def _losses(workdir):
    """[steps] train/loss of every logged step."""
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return np.asarray([r["train/loss"] for r in rows if "train/loss" in r])


def _assert_close(a: dict, b: dict, atol=1e-5, rtol=1e-4):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=atol, rtol=rtol, err_msg=k)


def _assert_same_training(a: dict, b: dict, learning_rate: float):
    """Parameters {path: array} of two runs of the same training whose sums ran in other
    orders (vmapped or not, one device or two). Adam divides by the gradient's running scale,
    so where a gradient is float noise around zero (a relu channel dead at the first steps;
    measured on the smoke model: second moments ~1e-16), the noise becomes a step of up to the
    learning rate: single entries may differ by up to it, on average far less. Measured (lr
    2e-3): vmapped against alone 7 of 7,925 entries over 1e-5, at most 7.3e-4, mean 1.6e-7;
    two devices against one at most 3.8e-4 (the same GroupNorm bias entry)."""
    _assert_close(a, b, atol=learning_rate, rtol=0)
    diff = np.concatenate([np.abs(a[k] - b[k]).ravel() for k in a])
    assert diff.mean() < 1e-6, diff.mean()
    assert (diff > 1e-5).mean() < 0.01, (diff > 1e-5).sum()


@pytest.fixture(scope="module")
def smoke_run(sphere_dataset, tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("smoke"))
    result = train.train_and_evaluate(smoke_config(sphere_dataset), workdir)
    return workdir, result


def test_sweep_members_defaults_and_index():
    c = train_freshnet.get_config("smoke")
    assert sweep_members(c) == [dict(train_occlusion_limit=0.95, seed=0)]
    c.sweep.members = [dict(seed=3), dict(train_occlusion_limit=0.5, seed=4)]
    assert sweep_members(c) == [dict(train_occlusion_limit=0.95, seed=3),
                                dict(train_occlusion_limit=0.5, seed=4)]  # fmt: skip
    c.sweep_index = 1
    assert sweep_members(c) == [dict(train_occlusion_limit=0.5, seed=4)]
    c.sweep.members = [dict(lr=1.0)]
    c.sweep_index = -1
    with pytest.raises(ValueError, match="unknown fields"):
        sweep_members(c)


def test_constant_axis_is_mean_train_axis(sphere_dataset):
    ds = read_dataset(sphere_dataset)
    axes = np.concatenate([ds.labels(s, 0.5).axis for s in ds.split("train")])
    expected = axes.sum(0) / np.linalg.norm(axes.sum(0))
    np.testing.assert_allclose(train.constant_axis(ds, 0.5), expected, atol=1e-12)
    # No label at a limit below every label's occlusion: no baseline, and no error either.
    lowest = min(float(np.min(ds.labels(s, 1.0).occlusion, initial=1.0)) for s in ds.split("train"))
    assert train.constant_axis(ds, lowest - 1e-3) is None


def test_train_batches_resume_replays_the_order(sphere_dataset):
    c = smoke_config(sphere_dataset)  # 8 train samples, batch 2: 4 steps per epoch
    ds = read_dataset(sphere_dataset)
    it = train.train_batches(ds, c, 0)
    run = [next(it) for _ in range(10)]
    it = train.train_batches(ds, c, 6)
    resumed = [next(it) for _ in range(4)]
    for a, b in zip(run[6:], resumed, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.gt_center, b.gt_center)
    # A new epoch is a new shuffle and augmentation.
    assert not np.array_equal(run[0].points, run[4].points)


def test_optimizer_schedule_warmup_then_cosine():
    c = train_freshnet.get_config("smoke")
    c.max_steps, c.optimizer.warmup_steps, c.optimizer.learning_rate = 100, 10, 1e-2
    _, schedule = make_optimizer(c)
    assert float(schedule(0)) == 0.0
    assert float(schedule(5)) == pytest.approx(5e-3)
    assert float(schedule(10)) == pytest.approx(1e-2)
    end = 1e-2 * c.optimizer.final_lr_fraction
    assert float(schedule(55)) == pytest.approx(end + (1e-2 - end) / 2, rel=1e-5)
    assert float(schedule(100)) == pytest.approx(end, rel=1e-5)


def test_update_best_keeps_each_members_best():
    m = 2
    variables = {"params": {"w": jnp.asarray([[1.0, 1.0], [2.0, 2.0]])}}
    state = TrainState(
        variables=variables, opt_state=(), key=jax.random.split(jax.random.key(0), m),
        step=jnp.int32(10), best_variables={"params": {"w": jnp.zeros((m, 2))}},
        best_metric=jnp.asarray([0.5, 0.5]), best_step=jnp.asarray([4, 4]),
        best_threshold=jnp.asarray([0.5, 0.5]),
    )  # fmt: skip
    new = update_best(state, jnp.asarray([0.7, 0.4]), jnp.asarray([0.3, 0.2]))
    np.testing.assert_array_equal(new.best_variables["params"]["w"], [[1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(new.best_metric, [0.7, 0.5])
    np.testing.assert_array_equal(new.best_step, [10, 4])
    np.testing.assert_allclose(new.best_threshold, [0.3, 0.5])


def test_with_image_branch_sets_every_member(tmp_path):
    m = 2
    variables = {
        "params": {
            "image_branch": {"conv": {"kernel": jnp.zeros((m, 2, 3))}},
            "head": {"bias": jnp.asarray([[1.0], [2.0]])},
        }
    }
    state = TrainState(
        variables=variables, opt_state=(), key=jax.random.split(jax.random.key(0), m),
        step=jnp.int32(0), best_variables=variables, best_metric=jnp.full((m,), -1.0),
        best_step=jnp.full((m,), -1), best_threshold=jnp.zeros((m,)),
    )  # fmt: skip
    weights = np.arange(6, dtype=np.float32).reshape(2, 3)
    model.save_image_branch({"image_branch": {"conv": {"kernel": weights}}}, tmp_path / "w.msgpack")
    new = with_image_branch(state, str(tmp_path / "w.msgpack"))
    for v in (new.variables, new.best_variables):
        np.testing.assert_array_equal(v["params"]["image_branch"]["conv"]["kernel"], [weights] * m)
        np.testing.assert_array_equal(v["params"]["head"]["bias"], [[1.0], [2.0]])
    model.save_image_branch(
        {"image_branch": {"conv": {"kernel": weights.T}}}, tmp_path / "t.msgpack"
    )
    with pytest.raises(ValueError, match="t.msgpack"):
        with_image_branch(state, str(tmp_path / "t.msgpack"))
    (tmp_path / "junk.msgpack").write_bytes(b"not msgpack at all")
    with pytest.raises(ValueError, match="junk.msgpack"):
        with_image_branch(state, str(tmp_path / "junk.msgpack"))
    # The model's tree with a number where an array belongs.
    scalar = flax.serialization.msgpack_serialize({"conv": {"kernel": 1}})
    (tmp_path / "scalar.msgpack").write_bytes(scalar)
    with pytest.raises(ValueError, match="scalar.msgpack"):
        with_image_branch(state, str(tmp_path / "scalar.msgpack"))


def test_image_weights_of_another_model_are_a_clear_error(sphere_dataset, tmp_path):
    """config.image_weights reaches the state: weights of another shape name their file."""
    model.save_image_branch({"image_branch": {"conv": {"kernel": np.zeros(3)}}}, tmp_path / "x.npk")
    c = smoke_config(sphere_dataset, image_weights=str(tmp_path / "x.npk"))
    with pytest.raises(ValueError, match="x.npk"):
        train.train_and_evaluate(c, str(tmp_path / "run"))
    assert not os.path.exists(tmp_path / "run" / "checkpoints")


@pytest.mark.slow
def test_smoke_writes_test_metrics(smoke_run, sphere_dataset):
    workdir, result = smoke_run
    with open(os.path.join(workdir, "eval", "test_metrics.json")) as f:
        written = json.load(f)
    assert isinstance(written, dict)
    for k in REQUIRED:
        assert k in written, k
        assert k in result, k
    assert written["best_step"] > 0
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    assert any("train/loss" in r for r in rows)
    assert any("eval/neutral_f1" in r for r in rows)
    assert all(np.isfinite(r["train/loss"]) for r in rows if "train/loss" in r)
    # The test runs at the threshold that maximised neutral F1 on validation at the best step.
    (at_best,) = [r for r in rows if r["step"] == written["best_step"] and "eval/f1" in r]
    if at_best["eval/best_neutral_f1"] > 0:
        assert at_best["eval/score_threshold"] == at_best["eval/best_neutral_threshold"]
    else:  # no true positive on validation: nothing to tune, the default threshold
        assert at_best["eval/score_threshold"] == metrics.DEFAULT_SCORE_THRESHOLD
    assert written["score_threshold"] == pytest.approx(at_best["eval/score_threshold"])
    # predict() with the restored best variables reproduces the test evaluation.
    config = smoke_config(sphere_dataset)
    best = restore_best_variables(workdir)
    images = train.predict(best[0], config, read_dataset(sphere_dataset), "test")
    assert len(images) == 4

    again = metrics.evaluate(
        images, config.test_occlusion_limit, score_threshold=written["score_threshold"],
        constant_axis=train.constant_axis(read_dataset(sphere_dataset), 0.95),
    )  # fmt: skip
    assert all(len(pred) > 0 for pred, _ in images)  # the smoke decoder keeps every score
    assert written["num_labels"] == sum(int(np.sum(lab.occlusion <= 0.85)) for _, lab in images)
    for k in REQUIRED:
        np.testing.assert_allclose(again[k], written[k], rtol=1e-6, equal_nan=True, err_msg=k)


@pytest.mark.slow  # 90-165 s; CI's smoke sweep trains and tests the same smoke model
def test_refiner_trains_and_gives_the_detections(sphere_dataset, tmp_path):
    c = smoke_config(sphere_dataset)
    c.model.refine.enabled = True
    result = train.train_and_evaluate(c, str(tmp_path))
    for k in REQUIRED:
        assert k in result, k
    rows = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    refine_loss = [r["train/loss/refine_axis"] for r in rows if "train/loss/refine_axis" in r]
    assert len(refine_loss) == c.max_steps and all(np.isfinite(refine_loss))
    # The detections' boxes are the refiner's at the first stage's candidates.
    from freshnet_jax import postprocess
    from freshnet_jax.data import batches
    from freshnet_jax.model import FreshNet, refine

    variables = restore_best_variables(str(tmp_path))[0]
    ds = read_dataset(sphere_dataset)
    images = train.predict(variables, c, ds, "test")
    batch = next(batches(ds, "test", c, 0, False, False, False))
    net = FreshNet(c)

    @jax.jit
    def refined_candidates(v, b):
        return refine(c, v["params"], b, postprocess.candidates(net.apply(v, b), c).centers)

    refined = refined_candidates(variables, batch)
    assert all(len(pred) > 0 for pred, _ in images)
    for i in range(len(batch.points)):
        pred = images[i][0]
        for center, size in zip(pred.centers, pred.sizes, strict=True):
            j = np.argmin(np.linalg.norm(np.asarray(refined.centers[i]) - center, axis=-1))
            np.testing.assert_allclose(refined.centers[i, j], center, atol=1e-5)
            np.testing.assert_allclose(np.exp(refined.log_size[i, j]), size, rtol=1e-5)


def test_bad_batch_size_is_a_clear_error(sphere_dataset, tmp_path):
    c = smoke_config(sphere_dataset)
    c.data.batch_size = 100
    with pytest.raises(ValueError, match="fewer than"):
        train.train_and_evaluate(c, str(tmp_path))


@pytest.mark.slow
def test_resume_equals_one_run(smoke_run, sphere_dataset, tmp_path):
    workdir, _ = smoke_run
    c = smoke_config(sphere_dataset)
    part = train.train_and_evaluate(c, str(tmp_path), stop_at_step=c.max_steps // 2 + 1)
    assert part["steps"] == c.max_steps // 2 + 1
    first = train._last_wall_seconds(
        [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    )
    train.train_and_evaluate(c, str(tmp_path))
    _assert_close(_params(str(tmp_path)), _params(workdir))
    # The resumed run's clock goes on from the first part's: wall seconds never fall.
    rows = [json.loads(line) for line in open(tmp_path / "metrics.jsonl")]
    walls = [r["train/wall_seconds"] for r in rows if "train/wall_seconds" in r]
    assert first > 0 and walls == sorted(walls) and walls[-1] > first


@pytest.mark.slow
def test_vmapped_members_equal_separate_runs(sphere_dataset, tmp_path):
    members = [dict(train_occlusion_limit=0.95, seed=0), dict(train_occlusion_limit=0.5, seed=1)]
    both = str(tmp_path / "both")
    result = train.train_and_evaluate(
        smoke_config(sphere_dataset, sweep=dict(members=members)), both
    )
    assert len(result["members"]) == 2
    written = json.load(open(os.path.join(both, "eval", "test_metrics.json")))
    assert [r["seed"] for r in written] == [0, 1]
    joint = _params(both)
    for k in range(2):
        one = str(tmp_path / f"m{k}")
        c = smoke_config(sphere_dataset, sweep=dict(members=members), sweep_index=k)
        r = train.train_and_evaluate(c, one)
        member_file = json.load(
            open(os.path.join(both, "eval", f"member_{k}", "test_metrics.json"))
        )
        for key in REQUIRED:
            np.testing.assert_allclose(r[key], member_file[key], rtol=1e-5, equal_nan=True)
        mine = {p: v[k : k + 1] for p, v in joint.items()}
        _assert_same_training(mine, _params(one), c.optimizer.learning_rate)


@pytest.mark.slow
def test_two_devices_equal_one(smoke_run, sphere_dataset, compilation_cache, tmp_path):
    workdir, _ = smoke_run
    code = (
        "import jax, sys; assert jax.device_count() == 2, jax.devices();"
        "from tests.test_freshnet_train import smoke_config; from freshnet_jax import train;"
        "train.train_and_evaluate(smoke_config(sys.argv[1]), sys.argv[2])"
    )
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["JAX_COMPILATION_CACHE_DIR"] = compilation_cache
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([sys.executable, "-c", code, sphere_dataset, str(tmp_path)], env=env,
                   check=True, cwd=root)  # fmt: skip
    # Reduction order differs across devices: `_assert_same_training`.
    two, one = _params(str(tmp_path)), _params(workdir)
    _assert_same_training(two, one, smoke_config(sphere_dataset).optimizer.learning_rate)
    np.testing.assert_allclose(_losses(str(tmp_path)), _losses(workdir), rtol=1e-4)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(smoke_run, sphere_dataset, compilation_cache, tmp_path):
    """A multi-host run, two processes of one CPU device each joined by the binary's
    --distributed (gloo collectives), trains the model one process trains; only process 0
    writes the metrics and the test results."""
    workdir, _ = smoke_run
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=compilation_cache)
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    port = _free_port()
    out = tmp_path / "run"
    command = [
        sys.executable, "-m", "experiments.train_freshnet",
        "--config=configs/train_freshnet.py:smoke", f"--config.dataset={sphere_dataset}",
        f"--workdir={out}", "--distributed", f"--coordinator_address=localhost:{port}",
        "--num_processes=2",
    ]  # fmt: skip
    pipe = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = [f"--process_id={k}" for k in range(2)]
    procs = [subprocess.Popen(command + [k], env=env, cwd=root, **pipe) for k in run]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs[0][-3000:] + logs[1][-3000:]
    assert "process 1 of 2, 1 local / 2 global devices" in logs[1]
    two, one = _params(str(out)), _params(workdir)
    _assert_same_training(two, one, smoke_config(sphere_dataset).optimizer.learning_rate)
    np.testing.assert_allclose(_losses(str(out)), _losses(workdir), rtol=1e-4)
    with open(out / "metrics.jsonl") as f:
        steps = [json.loads(line)["step"] for line in f]
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        assert steps == [json.loads(line)["step"] for line in f]  # written once, not twice
    written = json.load(open(out / "eval" / "test_metrics.json"))
    assert set(REQUIRED) <= set(written)


def test_flip_test_detections_are_mirror_equivariant():
    """With post.flip_test the forward averages a batch's predictions with its mirror image's:
    the detections of the mirrored batch are then the mirror images of the batch's (both
    stages; the plain forward of a random network is not equivariant)."""
    from freshnet_jax.data import MIRROR, mirror_batch
    from freshnet_jax.model import FreshNet
    from tests.test_freshnet_model import refine_config, refiner_setup

    c = refine_config()
    c.post.update(score_threshold=0.0, candidate_cell_m=0.0)
    _, batch, variables, _, _ = refiner_setup()  # the network of refine_config()
    stacked = jax.tree.map(lambda x: x[None], variables)

    def detections(flip):
        c.post.flip_test = flip
        forward = train.make_forward(FreshNet(c), c)
        return [jax.device_get(forward(stacked, b)) for b in (batch, mirror_batch(batch))]

    det, mirrored = detections(True)
    assert det.valid.sum() > 4
    np.testing.assert_array_equal(det.valid, mirrored.valid)
    v = np.asarray(det.valid)
    np.testing.assert_allclose(mirrored.scores[v], det.scores[v], rtol=1e-5)
    np.testing.assert_allclose(mirrored.centers[v], det.centers[v] * MIRROR, atol=1e-6)
    np.testing.assert_allclose(mirrored.axes[v], det.axes[v] * MIRROR, atol=1e-5)
    np.testing.assert_allclose(mirrored.sizes[v], det.sizes[v], rtol=1e-5)
    plain, plain_mirrored = detections(False)
    assert not np.allclose(plain_mirrored.scores, plain.scores, rtol=1e-3)
    # nms=False gives the candidates NMS sees: suppressing them gives the detections.
    cand = train.make_forward(FreshNet(c), c, nms=False)(stacked, batch)
    assert cand.scores.shape[-1] == min(c.post.pre_nms_topk, c.model.sa_centers[0])
    assert int(cand.valid.sum()) > int(plain.valid.sum())  # NMS removed some
    suppressed = jax.device_get(postprocess.suppress(jax.tree.map(lambda x: x[0], cand), c))
    for name in ("valid", "scores", "centers", "sizes", "axes"):
        np.testing.assert_array_equal(getattr(suppressed, name), getattr(plain, name)[0])
