"""3DGS training with MCMC densification: `train_and_evaluate(config, workdir)`.

Posed photos (COLMAP model or nerfstudio transforms.json) -> at most `cap_max` Gaussians,
initialised on the SfM points (or at random in the scene bounds), optimised with
0.8 L1 + 0.2 (1 - SSIM) + the MCMC opacity and scale regularisers, densified by MCMC
relocation / growth with noise injection, optionally refining the training camera poses.
One jitted step serves every image: photos are padded to the largest size and a mask keeps
the padding out of the loss; the SH degree grows through a coefficient mask, so nothing
recompiles when it does. The Gaussians live in a fixed-size pytree with an alive mask whose
size follows the growth in a few steps (`train_state.working_capacity`, 2 sizes per octave up
to cap_max): the step compiles once per size, and no step pays for slots growth will not
reach soon. Checkpoints (orbax) resume automatically from the workdir.

Writes WORKDIR/metrics.jsonl, WORKDIR/checkpoints/, WORKDIR/eval/ (metrics.json, renders
beside the photos, expected-depth PNGs) and WORKDIR/splat.ply.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging

from gsplat_jax import losses, optim, pose_refine
from gsplat_jax.camera import camera_center
from gsplat_jax.gaussians import Gaussians, from_points
from gsplat_jax.io import (
    SceneData,
    SceneError,
    atomic,
    load_colmap,
    load_images,
    load_transforms,
    scene_extent,
)
from gsplat_jax.io.ply import write_ply
from gsplat_jax.progress import MetricsWriter, ProgressBar
from gsplat_jax.rendering import rasterization, round_up_capacity
from gsplat_jax.strategy import mcmc
from gsplat_jax.train_eval import evaluate
from gsplat_jax.train_state import (
    TrainState,
    capacity_of,
    checkpoint_manager,
    pad_state,
    restore_or_none,
    save_args,
    working_capacity,
)


def mcmc_config(config) -> mcmc.MCMCConfig:
    """The MCMC strategy settings of config.mcmc, with the capacity config.cap_max."""
    return mcmc.MCMCConfig(cap_max=config.cap_max, **config.mcmc.to_dict())


def learning_rates(config) -> optim.LearningRates:
    return optim.LearningRates(**config.lrs.to_dict())


def load_scene(config: ml_collections.ConfigDict) -> SceneData:
    """The posed photos named by config.data (a COLMAP folder or a transforms.json)."""
    if not config.data:
        raise SceneError(
            "config.data is empty: set it (--config.data=PATH) to a folder with images/ and "
            "sparse/0/, or to a transforms.json"
        )
    path = os.path.expanduser(config.data)
    transforms = path if path.endswith(".json") else os.path.join(path, "transforms.json")
    if os.path.isfile(transforms) and not os.path.isdir(os.path.join(path, "sparse")):
        return load_transforms(transforms, downscale=config.downscale, test_every=config.test_every)
    return load_colmap(path, downscale=config.downscale, test_every=config.test_every)


@dataclasses.dataclass(frozen=True)
class Photos:
    """Training photos padded to one size. images: [N, H, W, 3] uint8, masks: [N, H, W] bool,
    Ks: [N, 3, 3], cam_from_world: [N, 4, 4] (numpy, host side)."""

    images: np.ndarray
    masks: np.ndarray
    Ks: np.ndarray
    cam_from_world: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        return self.images.shape[2], self.images.shape[1]


def padded_photos(scene: SceneData, indices) -> Photos:
    """Loads photos `indices` and pads them (bottom/right) to the largest of them."""
    photos = load_images(scene, indices)
    h = max(p.shape[0] for p in photos)
    w = max(p.shape[1] for p in photos)
    images = np.zeros((len(photos), h, w, 3), np.uint8)
    masks = np.zeros((len(photos), h, w), bool)
    for i, p in enumerate(photos):
        images[i, : p.shape[0], : p.shape[1]] = p
        masks[i, : p.shape[0], : p.shape[1]] = True
    idx = np.asarray(indices)
    return Photos(images, masks, scene.Ks[idx], scene.cam_from_world[idx])


INIT_MODES = ("sfm", "random", "sfm+random")


def init_gaussians(config, scene: SceneData, extent: float, key) -> Gaussians:
    """Gaussians on the SfM points ('sfm'; 'random' when the model has none), uniform in the
    camera bounds ('random', config.init_num_points of them), or both ('sfm+random': random
    ones give regions with few SfM points, such as a background, material to move), in a
    pytree of the working capacity for that many (`train_state.working_capacity`)."""
    if config.init not in INIT_MODES:
        raise ValueError(f"config.init must be one of {INIT_MODES}, got {config.init!r}")
    points, colors = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    if config.init != "random" and scene.points.shape[0] > 0:
        points, colors = scene.points, np.asarray(scene.colors)
        if np.issubdtype(colors.dtype, np.integer):
            colors = colors.astype(np.float32) / 255.0
    if config.init != "sfm" or points.shape[0] == 0:
        centres = camera_center(scene.cam_from_world)
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel()[-1])
        mid = centres.mean(axis=0)
        extra = mid + rng.uniform(-1.0, 1.0, (config.init_num_points, 3)) * extent
        points = np.concatenate([points, extra.astype(np.float32)])
        colors = np.concatenate([colors, rng.uniform(0.0, 1.0, (config.init_num_points, 3))])
    if points.shape[0] > config.cap_max:
        pick = np.random.default_rng(config.seed).choice(points.shape[0], config.cap_max, False)
        points, colors = points[pick], colors[pick]
    capacity = working_capacity(points.shape[0], config.cap_max, config.mcmc.grow_rate)
    return from_points(
        points, colors, capacity=capacity, sh_degree=config.sh_degree,
        opacity=config.init_opacity, scale_multiplier=config.init_scale,
    )  # fmt: skip


def sh_mask(step, interval: int, max_degree: int, num_bases: int) -> jax.Array:
    """[K] 1 for the SH coefficients active at `step` (degree += 1 every `interval` steps)."""
    degree = jnp.minimum(max_degree, step // max(interval, 1))
    return (jnp.arange(num_bases) < (degree + 1) ** 2).astype(jnp.float32)


def render_train(params, alive, K, viewmat, step, config, width, height, capacity):
    """Renders the splat with the SH degree of `step`. -> (rgb [H, W, 3], info)."""
    g = optim.merge(params, alive)
    coeffs = (
        g.sh
        * sh_mask(step, config.sh_degree_interval_steps, config.sh_degree, g.sh.shape[1])[
            None, :, None
        ]
    )
    bg = jnp.asarray(config.background, jnp.float32)
    rgb, _, info = rasterization(
        g.means, g.quats, g.scales, g.opacities, coeffs, viewmat, K, width=width, height=height,
        sh_degree=g.sh_degree, backgrounds=bg, tile_size=config.tile_size, capacity=capacity,
    )  # fmt: skip
    return rgb, info


def train_view(seed: int, step: int, num_views: int) -> int:
    """The training view of a step: a function of (seed, step) only, so resumes replay it."""
    return int(np.random.default_rng([seed, step]).integers(num_views))


def initial_capacity(state, photos: Photos, config) -> int:
    """Intersection buffer for the first steps: the largest count over the training views."""
    width, height = photos.size
    needed = 0
    for K, viewmat in zip(photos.Ks, photos.cam_from_world, strict=True):
        _, info = render_train(state.params, state.alive, jnp.asarray(K), jnp.asarray(viewmat),
                               state.step, config, width, height, None)  # fmt: skip
        needed = max(needed, int(info["num_intersections"]))
    return round_up_capacity(needed * 5 // 4)


def make_train_step(config, extent, optimizer, pose_optimizer, width, height, capacity):
    """The jitted step: (state, image, mask, K, viewmat, camera index) -> (state, metrics)."""
    strategy, rates = mcmc_config(config), learning_rates(config)

    def loss_fn(params, corrections, alive, image, mask, K, viewmat, cam, step):
        if config.pose_refine:
            viewmat = pose_refine.apply_correction(viewmat, corrections[cam])
        rgb, info = render_train(params, alive, K, viewmat, step, config, width, height, capacity)
        rgb = jnp.where(mask[..., None], rgb, image)  # padding contributes nothing
        n_valid = jnp.maximum(jnp.sum(mask), 1)
        l1 = jnp.sum(jnp.abs(rgb - image) * mask[..., None]) / (3 * n_valid)
        ssim = losses.ssim(rgb, image, mask=mask)
        g = optim.merge(params, alive)
        loss = (1.0 - config.ssim_lambda) * l1 + config.ssim_lambda * (1.0 - ssim)
        loss = loss + strategy.opacity_reg * mcmc.opacity_reg(g)
        loss = loss + strategy.scale_reg * mcmc.scale_reg(g)
        aux = dict(l1=l1, ssim=ssim, rgb=rgb, info=info)
        return loss, aux

    grad_fn = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)

    @jax.jit
    def train_step(state: TrainState, image, mask, K, viewmat, cam):
        image = image.astype(jnp.float32) / 255.0
        (loss, aux), (g_params, g_corr) = grad_fn(
            state.params, state.corrections, state.alive, image, mask, K, viewmat, cam, state.step
        )
        updates, opt_state = optimizer.update(g_params, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        corrections, pose_opt_state = state.corrections, state.pose_opt_state
        if config.pose_refine:
            c_updates, pose_opt_state = pose_optimizer.update(g_corr, pose_opt_state, corrections)
            corrections = optax.apply_updates(corrections, c_updates)
        key, k_mcmc = jax.random.split(state.key)
        means_lr = optim.means_schedule(rates, extent, config.max_steps)(state.step)
        mcmc_state, gaussians, opt_state = mcmc.step(
            strategy, state.mcmc_state, optim.merge(params, state.alive), opt_state, state.step,
            means_lr, k_mcmc,
        )  # fmt: skip
        params, alive = optim.split(gaussians)
        info = aux["info"]
        new_state = dataclasses.replace(
            state, params=params, alive=alive, opt_state=opt_state, corrections=corrections,
            pose_opt_state=pose_opt_state, mcmc_state=mcmc_state, key=key, step=state.step + 1,
        )  # fmt: skip
        mse = jnp.sum((aux["rgb"] - image) ** 2 * mask[..., None]) / (3 * jnp.sum(mask))
        metrics = dict(
            loss=loss, l1=aux["l1"], ssim=aux["ssim"], psnr=-10.0 * jnp.log10(mse),
            num_alive=jnp.sum(alive), num_intersections=info["num_intersections"],
            overflow=info["overflow"],
        )  # fmt: skip
        return new_state, metrics

    return train_step


def optimizers(config, extent: float):
    """(Gaussians' optimiser, pose corrections' optimiser)."""
    gaussians = optim.make_optimizer(learning_rates(config), extent, config.max_steps)
    return gaussians, optax.adam(config.pose_lr)


def latest_state(manager, config, scene: SceneData, extent: float) -> TrainState:
    """The state of the latest checkpoint of `manager`, or the initial state (step 0)."""
    key, k_init = jax.random.split(jax.random.key(config.seed))
    optimizer, pose_optimizer = optimizers(config, extent)
    params, alive = optim.split(init_gaussians(config, scene, extent, k_init))
    corrections = pose_refine.init_corrections(len(scene.train_indices))
    state = TrainState(
        params=params, alive=alive, opt_state=optimizer.init(params), corrections=corrections,
        pose_opt_state=pose_optimizer.init(corrections), mcmc_state=mcmc.init_state(), key=key,
        step=jnp.int32(0),
    )  # fmt: skip
    restored = restore_or_none(manager, state, slots=True)
    return state if restored is None else restored


def train_and_evaluate(
    config: ml_collections.ConfigDict, workdir: str, stop_at_step: int | None = None
) -> dict:
    """Trains a splat on config.data and evaluates it on the held-out views.

    `stop_at_step` ends the run early (checkpointed, so a later call resumes it) while the
    schedules still span config.max_steps. Returns the evaluation metrics (also written to
    WORKDIR/eval/metrics.json).
    """
    os.makedirs(workdir, exist_ok=True)
    scene = load_scene(config)  # validates every input before anything trains
    extent = scene_extent(scene)
    photos = padded_photos(scene, scene.train_indices)
    width, height = photos.size
    logging.info("scene %s: %d train / %d test images, %dx%d, extent %.3f, %d SfM points",
                 scene.source, len(scene.train_indices), len(scene.test_indices), width, height,
                 extent, scene.points.shape[0])  # fmt: skip

    optimizer, pose_optimizer = optimizers(config, extent)
    manager = checkpoint_manager(os.path.join(workdir, "checkpoints"), config)
    state = latest_state(manager, config, scene, extent)
    if int(state.step):
        logging.info("resumed from step %d", int(state.step))

    capacity = initial_capacity(state, photos, config)
    steps = {}
    writer = MetricsWriter(os.path.join(workdir, "metrics.jsonl"))
    writer.truncate_after(int(state.step))
    last = config.max_steps if stop_at_step is None else min(stop_at_step, config.max_steps)
    bar = ProgressBar(last, start=int(state.step))
    t_start, first_step = None, int(state.step)  # timing starts after the compiling step
    while int(state.step) < last:
        i = train_view(config.seed, int(state.step), len(scene.train_indices))
        batch = (photos.images[i], photos.masks[i], photos.Ks[i], photos.cam_from_world[i], i)
        if capacity not in steps:
            steps[capacity] = make_train_step(
                config, extent, optimizer, pose_optimizer, width, height, capacity
            )
        saved = state
        state, metrics = steps[capacity](state, *batch)
        if bool(metrics["overflow"]):
            # The intersection buffer was too small: redo the step with a larger one.
            capacity = round_up_capacity(int(metrics["num_intersections"]) * 5 // 4)
            state = saved
            continue
        if int(metrics["num_intersections"]) > 0.9 * capacity:
            capacity = round_up_capacity(int(metrics["num_intersections"]) * 5 // 4)
        slots = working_capacity(int(metrics["num_alive"]), config.cap_max, config.mcmc.grow_rate)
        if slots > capacity_of(state):  # room for the next growth (compiles the step once more)
            state = pad_state(state, slots)
        step = int(state.step)
        if t_start is None:
            t_start, first_step = time.perf_counter(), step
        if step % config.log_every_steps == 0 or step == last:
            values = {k: float(v) for k, v in metrics.items() if k != "overflow"}
            writer.write(step, **{f"splat/{k}": v for k, v in values.items()},
                         **{"splat/seconds_per_step": bar.seconds_per_step()})  # fmt: skip
        bar.update(step, loss=float(metrics["loss"]), psnr=float(metrics["psnr"]),
                   alive=int(metrics["num_alive"]))  # fmt: skip
        if step % config.checkpoint_every_steps == 0 or step == last:
            manager.save(step, args=save_args(state))
    bar.close()
    manager.wait_until_finished()
    done = int(state.step) - first_step
    seconds_per_step = (time.perf_counter() - t_start) / done if done else None

    gaussians = optim.merge(state.params, state.alive)
    test_cams = (scene.Ks[scene.test_indices], scene.cam_from_world[scene.test_indices])
    result = evaluate(gaussians, scene, config, os.path.join(workdir, "eval"), test_cams)
    result.update(num_gaussians=int(jnp.sum(state.alive)), steps=int(state.step),
                  seconds_per_step=seconds_per_step)  # fmt: skip
    write_ply(os.path.join(workdir, "splat.ply"), gaussians)
    atomic.write_json(
        os.path.join(workdir, "eval", "metrics.json"), result, indent=2, sort_keys=True
    )
    return result
