"""Config of 3DGS-MCMC training (`gsplat_jax.train.train_and_evaluate`).

    python -m experiments.train_splat --config=configs/train_splat.py --workdir=DIR \
        --config.data=PATH [--config.downscale=4] [--config.max_steps=7000]

Variants after ':': `smoke` (seconds, for tests), `paper` (the paper's settings: cap 7,000,000,
37,000 steps, pose refinement; for a GPU machine). The paper trained on images at 3200 px:
set --config.downscale for the photos at hand (6048 px photos: 2).
"""

from __future__ import annotations

import dataclasses

import ml_collections

from gsplat_jax.optim import LearningRates
from gsplat_jax.strategy.mcmc import MCMCConfig


def _fields(obj, drop=()) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name not in drop}
    )


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    variant = arg or "default"
    if variant not in ("default", "smoke", "paper"):
        raise ValueError(f"unknown variant {variant!r} (default, smoke, paper)")
    c = ml_collections.ConfigDict()
    c.data = ""  # a folder with images/ and sparse/0/, or a transforms.json
    c.downscale = 1
    c.test_every = 8
    c.seed = 0
    c.max_steps = 30_000
    c.cap_max = 1_000_000
    c.sh_degree = 3
    c.sh_degree_interval_steps = 1000
    c.init = "sfm"  # "random" (init_num_points in the camera bounds) or "sfm+random" (both)
    c.init_num_points = 100_000  # for init="random"
    c.init_opacity = 0.5
    c.init_scale = 1.0
    c.background = (0.0, 0.0, 0.0)
    c.ssim_lambda = 0.2
    c.lrs = _fields(LearningRates())
    c.mcmc = _fields(MCMCConfig(), drop=("cap_max",))  # the capacity is c.cap_max
    c.pose_refine = False
    c.pose_lr = 1e-4
    c.tile_size = 8  # faster than 16 on CPU (benchmarks/render.py)
    c.log_every_steps = 100
    c.checkpoint_every_steps = 1000
    c.keep_checkpoints = 2
    if variant == "smoke":
        c.max_steps = 20
        c.cap_max = 2_000
        c.log_every_steps = 5
        c.checkpoint_every_steps = 10
        c.mcmc.update(refine_start_steps=5, refine_every_steps=5, refine_stop_steps=15)
    elif variant == "paper":
        c.max_steps = 37_000
        c.cap_max = 7_000_000
        c.tile_size = 16
        c.pose_refine = True
    return c
