r"""Builds the labelled datasets (original photos and orbit views) of a scene from its splat.

  python -m experiments.build_dataset --config=configs/build_dataset.py --workdir=DIR \
      --config.orchard=ORCHARD_DIR --config.splat=SPLAT_PLY

See orchard/build.py for what DIR holds afterwards.
"""

from __future__ import annotations

import json

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache
from orchard import build

_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/build_dataset.py[:variant]")
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    compile_cache.enable(_WORKDIR.value)
    logging.info("devices: %s", jax.devices())
    logging.info("config:\n%s", _CONFIG.value)
    summary = build.build_datasets(_CONFIG.value, _WORKDIR.value)
    logging.info("build: %s", json.dumps(summary, default=str))


if __name__ == "__main__":
    app.run(main)
