r"""The dataset-size sweep (paper section 2.4.2, Table 4, Figures 16-18), end to end.

  python -m experiments.dataset_size_sweep --config=configs/dataset_size_sweep.py --workdir=DIR
  python -m experiments.dataset_size_sweep --config=configs/dataset_size_sweep.py:smoke \
      --workdir=DIR

Shares the orchard, splat and dataset stages with the occlusion sweep (same WORKDIR, same
configs: they are built once). Models train at the 95% limit on subsets of the original,
rendered or mixed labels, counted relative to the original train split's labels at that
limit, and are tested on the original test images at 85%.
"""

from __future__ import annotations

import ml_collections

from configs.occlusion_sweep import common


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    variant = arg or "default"
    if variant not in ("default", "smoke", "paper"):
        raise ValueError(f"unknown dataset_size_sweep variant {variant!r} (default, smoke, paper)")
    c = common(variant)
    c.variant = variant
    c.train_limit = 0.95
    c.test_limits = (0.85,)
    c.report_test_limit = 0.85
    c.seeds = (0,)
    c.fractions = ml_collections.ConfigDict(
        dict(
            original=(0.125, 0.25, 0.5, 1.0),
            rendered=(0.125, 0.25, 0.5, 1.0),
            mixed=(0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
        )
    )
    c.record_axes = True
    if variant == "smoke":
        c.fractions.original, c.fractions.rendered, c.fractions.mixed = (0.5,), (0.5,), (1.0,)
    return c
