"""Training quality and speed on the shared bust photos (23 real images, every 8th held out).

    python -m benchmarks.train_bust [--downscale 4] [--steps 1000,3000,7000] [--workdir DIR] \
        [--init sfm|random|sfm+random --init-num-points N] [--set key=value ...]

Trains with configs/train_splat.py on ../shared/data/bust, stopping at each checkpoint of
`--steps` (each stage resumes the previous one from its checkpoint), and prints held-out PSNR
and SSIM (mean over the held-out views, then each view's PSNR), seconds per step, Gaussians
alive, the wall time so far and the process's peak RSS;
then, on the final state, the time of a whole training step beside that of the renderer's
forward+backward alone (median of 10), which says how much of a step the rest (SSIM, Adam,
MCMC) takes. Runs on whatever device JAX picks; use `--downscale 1` on a GPU for full
resolution.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import logging

from benchmarks import add_set_argument, parse_sets
from configs import train_splat
from gsplat_jax import train
from gsplat_jax.io import scene_extent
from gsplat_jax.strategy import mcmc
from gsplat_jax.train_state import capacity_of, checkpoint_manager

BUST = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bust"


def _median_seconds(fn, repeats: int = 10) -> float:
    jax.block_until_ready(fn(0))  # compiles
    times = []
    for k in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(k))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def step_breakdown(config, workdir: Path) -> str:
    """A whole training step against the render's forward+backward, on the latest state."""
    scene = train.load_scene(config)
    extent = scene_extent(scene)
    manager = checkpoint_manager(str(workdir / "checkpoints"), config)
    state = train.latest_state(manager, config, scene, extent)
    manager.close()
    photos = train.padded_photos(scene, scene.train_indices)
    width, height = photos.size
    capacity = train.initial_capacity(state, photos, config)
    step = train.make_train_step(config, extent, *train.optimizers(config, extent), width,
                                 height, capacity)  # fmt: skip

    def view(k):
        i = k % len(photos.Ks)
        return photos.images[i], photos.masks[i], photos.Ks[i], photos.cam_from_world[i], i

    @jax.jit
    def render_grads(params, image, mask, K, viewmat, cam):
        del mask, cam  # the step's other inputs: the render needs only the camera

        def l1(p):
            rgb, _ = train.render_train(p, state.alive, K, viewmat, state.step, config, width,
                                        height, capacity)  # fmt: skip
            return jnp.mean(jnp.abs(rgb - image.astype(jnp.float32) / 255.0))

        return jax.grad(l1)(params)

    # One step later: a checkpoint's step (a multiple of 100) is one where MCMC relocates and
    # grows, which the 99 steps after it do not.
    probe = dataclasses.replace(state, step=state.step + 1)
    assert not bool(mcmc.refine_due(train.mcmc_config(config), probe.step))
    whole = _median_seconds(lambda k: step(probe, *view(k)))
    render = _median_seconds(lambda k: render_grads(state.params, *view(k)))
    return (f"step {int(probe.step)}, {int(jnp.sum(state.alive))} Gaussians in "
            f"{capacity_of(state)} slots: whole step {whole:.3f} s, render forward+backward "
            f"{render:.3f} s (the rest {1 - render / whole:.0%} of a step)")  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--downscale", type=int, default=4)
    parser.add_argument("--steps", default="1000,3000,7000")
    parser.add_argument("--cap-max", type=int, default=300_000)
    parser.add_argument("--init", default="sfm", help="sfm | random | sfm+random")
    parser.add_argument("--init-num-points", type=int, default=20_000, help="random ones")
    parser.add_argument("--workdir", type=Path, default=None, help="default: a temporary folder")
    add_set_argument(parser)
    args = parser.parse_args()
    if not BUST.exists():
        raise SystemExit(f"error: {BUST} not found (the shared data folder beside the repo)")
    logging.set_verbosity(logging.WARNING)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="train_bust_"))
    stages = [int(s) for s in args.steps.split(",")]

    config = train_splat.get_config()
    config.data = str(BUST)
    config.downscale = args.downscale
    config.cap_max = args.cap_max
    config.init, config.init_num_points = args.init, args.init_num_points
    overrides = parse_sets(args.set)
    if "max_steps" in overrides:  # it would be overwritten below
        raise SystemExit("error: --set max_steps=...: the last of --steps is the run's length")
    config.update_from_flattened_dict(overrides)
    config.max_steps = stages[-1]  # the learning-rate schedule spans the whole run
    print(f"bust at 1/{config.downscale}, cap_max {config.cap_max}, init {config.init}, "
          f"overrides {args.set}, workdir {workdir}")  # fmt: skip
    header = ("steps", "psnr", "ssim", "s/step", "alive", "wall s", "RSS GiB")
    print(" ".join(f"{h:>8}" for h in header))
    start = time.perf_counter()
    for stop in stages:
        result = train.train_and_evaluate(config, str(workdir), stop_at_step=stop)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        row = (f"{stop}", f"{result['psnr']:.2f}", f"{result['ssim']:.4f}",
               f"{result['seconds_per_step'] or float('nan'):.3f}", f"{result['num_gaussians']}",
               f"{time.perf_counter() - start:.0f}", f"{rss:.2f}")  # fmt: skip
        views = ", ".join(f"{name} {m['psnr']:.2f}" for name, m in result["per_view"].items())
        print(" ".join(f"{v:>8}" for v in row) + f"  ({views})", flush=True)
    print(step_breakdown(config, workdir))


if __name__ == "__main__":
    main()
