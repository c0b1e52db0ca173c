r"""Writes the exact, truth-labelled orbit views of a synthetic orchard (orchard/truth_views.py):
the build's orbit grid and sample ids, each view the exact render of its tree alone.

  python -m experiments.truth_views --config=configs/build_dataset.py --workdir=DIR \
      --config.orchard=ORCHARD_DIR

DIR becomes a dataset folder (orchard.dataset layout) for experiments.train_freshnet.
"""

from __future__ import annotations

import json

from absl import app, flags, logging
from ml_collections import config_flags

from orchard import truth_views

_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/build_dataset.py[:variant]")
_WORKDIR = flags.DEFINE_string("workdir", None, "the dataset folder to write")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    summary = truth_views.build_truth_views(_CONFIG.value, _WORKDIR.value)
    logging.info("truth views: %s", json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
