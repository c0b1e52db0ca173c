r"""The dataset-size sweep, end to end from one command (configs/dataset_size_sweep.py).

  python -m experiments.dataset_size_sweep --config=configs/dataset_size_sweep.py --workdir=DIR

Builds (or reuses) the chain up to the datasets, then one subset per (kind, fraction, seed)
(orchard.dataset_sampling), trains a model on each, tests it on the original test images and
writes the dataset-size section of WORKDIR/report/REPORT.md.
"""

from __future__ import annotations

import sys
import time

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache, pipeline, subsets, sweep
from experiments.analysis import report

_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/dataset_size_sweep.py[:v]")
_WORKDIR = flags.DEFINE_string("workdir", None, "output folder (stages are cached in it)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    config, workdir = _CONFIG.value, _WORKDIR.value
    compile_cache.enable(workdir)
    logging.info("devices: %s", jax.devices())
    start = time.time()
    prepared = pipeline.prepare(workdir, config)
    roles, members, reference = subsets.size_roles(workdir, config, prepared)
    rows = sweep.run_members(workdir, config, members, roles)
    if rows is None:
        return
    rows = [subsets.size_row(r, roles) for r in rows]
    command = " ".join(["python -m experiments.dataset_size_sweep"] + sys.argv[1:])
    context = dict(
        commands=[command],
        configs={"dataset_size_sweep": config},
        train_limit=config.train_limit,
        test_limit=config.test_limits[0],
        reference_labels=reference,
        **subsets.effort(prepared),
    )
    path = report.write_dataset_size_report(rows, f"{workdir}/report", context)
    logging.info("dataset-size sweep: %s (%.0f s)", path, time.time() - start)


if __name__ == "__main__":
    app.run(main)
