r"""The occlusion sweep (paper section 2.4.1, Tables 2-3, Figures 12-15), end to end.

  python -m experiments.occlusion_sweep --config=configs/occlusion_sweep.py --workdir=runs/occ
  python -m experiments.occlusion_sweep --config=configs/occlusion_sweep.py:smoke --workdir=DIR
  python -m experiments.occlusion_sweep --config=configs/occlusion_sweep.py:paper --workdir=DIR \
      --config.scene.kind=colmap --config.scene.path=SCENE \
      --config.dataset.annotations.source=paper_ply --config.dataset.annotations.path=ANN

Every stage (orchard, splat, datasets, training chunks, evaluation) is cached under WORKDIR by
the key of its config; see experiments/pipeline.py and experiments/sweep.py. One member per
process for a cluster: --config.sweep_index=k (k < number of members), then
--config.merge=True to write the report. Variants after ':': `smoke` (CI: minutes on 2 cores,
checks the wiring, not the quality), default (the synthetic orchard on a 2-core CPU),
`paper` (the paper's grids and sizes, for a GPU machine and real data).
"""

from __future__ import annotations

import ml_collections

from configs import build_dataset, orchard, train_freshnet, train_splat

TRAIN_LIMITS = (1.0, 0.95, 0.85, 0.75, 0.65, 0.55)
TEST_LIMITS = (1.0, 0.999, 0.99, 0.95, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.55, 0.5)


def common(variant: str) -> ml_collections.ConfigDict:
    """The chain's stages (shared with configs/dataset_size_sweep.py)."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.scene = ml_collections.ConfigDict(
        dict(kind="synthetic", path="", orchard=orchard.get_config(
            "smoke" if variant == "smoke" else "paper" if variant == "paper" else None))
    )  # fmt: skip
    c.splat_ply = ""  # an existing splat instead of training one
    c.splat = train_splat.get_config("paper" if variant == "paper" else "default")
    c.dataset = build_dataset.get_config(variant)
    c.train = train_freshnet.get_config(variant)
    c.bootstrap = ml_collections.ConfigDict(dict(n_resamples=200, seed=0, confidence=0.95))
    # Tukey's HSD runs on the scores of `folds` disjoint folds of the test images (each photo
    # or view whole, dealt by `seed`), averaged over the training seeds: independent units.
    c.tukey = ml_collections.ConfigDict(dict(folds=10, seed=0))
    c.sweep_index = -1
    c.merge = False
    c.members_per_run = 6
    c.report_test_limit = 0.85  # the test limit of each training run's own test_metrics.json
    if variant == "default":
        # Sized for a 2-core CPU: see README.md for the run time and what the sizes cost.
        s = c.splat
        s.downscale, s.max_steps, s.cap_max = 2, 2000, 150_000
        s.mcmc.update(refine_start_steps=300, refine_every_steps=100, refine_stop_steps=1800)
        s.checkpoint_every_steps = 500
        t = c.train
        t.data.num_points, t.data.batch_size = 4096, 4
        t.max_steps, t.eval_every_steps, t.checkpoint_every_steps = 400, 200, 200
        t.log_every_steps = 20
        t.optimizer.warmup_steps = 50
    elif variant == "smoke":
        c.scene.orchard.world.num_trees = 3  # a train, a val and a test tree
        s = c.splat
        # 300 steps (~50 s more than 60 on the 2-core CPU, 14.6 dB): at 60 (8.9 dB) the fruits
        # are lost in the blobs and every training label of the smoke reads over 90% occluded.
        s.max_steps, s.cap_max = 300, 20_000
        s.mcmc.update(refine_start_steps=20, refine_every_steps=20, refine_stop_steps=250)
        s.log_every_steps, s.checkpoint_every_steps = 50, 300
        c.bootstrap.n_resamples = 100
    return c


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    variant = arg or "default"
    if variant not in ("default", "smoke", "paper"):
        raise ValueError(f"unknown occlusion_sweep variant {variant!r} (default, smoke, paper)")
    c = common(variant)
    c.variant = variant
    c.sources = ("original", "rendered")
    c.train_limits = TRAIN_LIMITS
    c.test_limits = TEST_LIMITS
    c.seeds = (0,)
    if variant == "smoke":
        # The smoke's splat reads most of its few training fruits over 70% occluded: a lower
        # limit would leave a member with next to no labels (none: refused before training).
        c.train_limits = (1.0, 0.75)
        c.test_limits = (1.0, 0.85, 0.5)
    return c
