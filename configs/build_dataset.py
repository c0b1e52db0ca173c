r"""Config of the dataset build (`orchard.build.build_datasets`): labels for every photo and
every orbit view from one 3D annotation per fruit.

  python -m experiments.build_dataset --config=configs/build_dataset.py --workdir=DIR \
      --config.orchard=ORCHARD_DIR --config.splat=SPLAT_PLY
  python -m experiments.build_dataset --config=configs/build_dataset.py:smoke --workdir=DIR \
      --config.orchard=ORCHARD_DIR --config.splat=SPLAT_PLY

ORCHARD_DIR is the synthetic orchard (experiments.make_orchard) or a user's scene: images/,
sparse/0/, trees.json, and the annotations named by --config.annotations.source=clouds|paper_ply
--config.annotations.path=FOLDER. Variants after ':': `smoke` (seconds: a few tiny orbit views),
default (a CPU-sized orbit grid: 48 views a tree at 325 px), `paper` (the paper's 4,032 views a
tree at 1300 px and 4 x 5 patches of 1300 px of 6048 x 4024 photos; for a GPU machine).
"""

from __future__ import annotations

import ml_collections

from orchard import build


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    variant = arg or "default"
    if variant not in ("default", "smoke", "paper"):
        raise ValueError(f"unknown build_dataset variant {variant!r} (default, smoke, paper)")
    c = build.default_config()
    o = c.orbit
    if variant in ("default", "smoke"):
        o.height_steps, o.roll_steps, o.pitch_steps, o.yaw_steps, o.distance_steps = 2, 1, 2, 12, 1
        o.scale = 0.25  # 325 x 325 px with the paper's field of view
    if variant == "smoke":
        o.height_steps, o.pitch_steps, o.yaw_steps = 1, 1, 3
        o.scale = 0.1
        c.annotations.num_points = 300_000
        c.annotations.min_points = 20
    elif variant == "paper":
        c.patches.rows, c.patches.cols, c.patches.size = 4, 5, 1300
        c.annotations.num_points = 50_000_000
    return c
