"""Trains FreshNet (one model, or a sweep of members in one vmapped step) and tests it.

    python -m experiments.train_freshnet --config=configs/train_freshnet.py[:smoke] \
        --workdir=DIR --config.dataset=PATH [--config.sweep_index=k] [--distributed]

Resumes from DIR/checkpoints; writes DIR/metrics.jsonl and DIR/eval/test_metrics.json. Data
parallel over every device; with --distributed, over every device of every process of a
multi-host run (one such process per host, the same command and a shared DIR;
experiments/distributed.py).
"""

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache, distributed
from freshnet_jax.train import train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "training config", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder (resumes from its checkpoints)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    distributed.initialize()
    compile_cache.enable(_WORKDIR.value)
    logging.info("devices: %s", jax.devices())
    logging.info("config:\n%s", _CONFIG.value)
    result = train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    for k, m in enumerate(result["members"]):
        logging.info("member %d (limit %.2f, seed %d): neutral F1 %.3f, centre error %.1f mm, "
                     "angle error %.1f deg (constant axis %.1f)", k, m["train_occlusion_limit"],
                     m["seed"], m["neutral_f1"], m["position_error_mm"], m["angle_error_deg"],
                     m["constant_axis_angle_error_deg"])  # fmt: skip
    logging.info("%d steps, %.1f samples/s", result["steps"], result["samples_per_second"] or 0)


if __name__ == "__main__":
    app.run(main)
