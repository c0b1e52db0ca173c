"""Trains a 3DGS-MCMC splat on posed photos.

    python -m experiments.train_splat --config=configs/train_splat.py --workdir=DIR \
        --config.data=PATH
"""

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache
from gsplat_jax.train import train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "training config", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder (resumes from its checkpoints)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    compile_cache.enable(_WORKDIR.value)
    logging.info("devices: %s", jax.devices())
    logging.info("config:\n%s", _CONFIG.value)
    result = train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    if result["psnr"] is None:
        logging.info("eval: no held-out views (test_every = 0)")
    else:
        logging.info("eval: psnr %.2f ssim %.4f", result["psnr"], result["ssim"])
    logging.info("%d Gaussians, %s s/step", result["num_gaussians"], result["seconds_per_step"])


if __name__ == "__main__":
    app.run(main)
