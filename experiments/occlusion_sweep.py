r"""The occlusion sweep, end to end from one command (configs/occlusion_sweep.py).

  python -m experiments.occlusion_sweep --config=configs/occlusion_sweep.py --workdir=runs/occ

Makes (or reuses) the orchard, the splat and the datasets, trains one model per source, train
occlusion limit and seed (vmapped chunks), evaluates each at every test limit with bootstrap
intervals, and writes WORKDIR/report/ (REPORT.md, CSVs, figures).
"""

from __future__ import annotations

import sys
import time

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from experiments import compile_cache, pipeline, sweep
from experiments.analysis import report

_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/occlusion_sweep.py[:variant]")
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
    members = [
        dict(source=s, role=s, train_limit=float(lim), seed=int(seed))
        for s in config.sources for lim in config.train_limits for seed in config.seeds
    ]  # fmt: skip
    rows = sweep.run_members(workdir, config, members, {s: prepared[s] for s in config.sources})
    if rows is None:
        return
    command = " ".join(["python -m experiments.occlusion_sweep"] + sys.argv[1:])
    context = dict(commands=[command], configs={"occlusion_sweep": config})
    path = report.write_occlusion_report(rows, f"{workdir}/report", context)
    logging.info("occlusion sweep: %s (%.0f s)", path, time.time() - start)


if __name__ == "__main__":
    app.run(main)
