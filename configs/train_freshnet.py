"""Config of FreshNet training (`freshnet_jax.train.train_and_evaluate`).

    python -m experiments.train_freshnet --config=configs/train_freshnet.py --workdir=DIR \
        --config.dataset=PATH [--config.max_steps=20000] [--config.data.batch_size=8]

The FreshNet fields (data, augment, model, loss, post) are `freshnet_jax.model.
default_model_config()`, embedded at the top level; the training fields sit beside them.
Labels up to `train_occlusion_limit` train the model (a loss mask, so one batch serves every
member of a sweep); validation and test count labels up to `test_occlusion_limit` (paper: 95%
and 85%). `sweep.members` trains several models in one vmapped step, each a dict with
train_occlusion_limit and / or seed (missing fields come from the scalars above);
`--config.sweep_index=k` trains member k alone.

Variants after ':': `smoke` (a tiny model, seconds on CPU, for tests), `paper` (AdamW at
1e-3, weight decay 1e-4, clipping at 10 as in TR3D, which FRESHNet builds on; the paper does
not state its schedule; for a GPU machine).
"""

from __future__ import annotations

import ml_collections

from freshnet_jax.model import default_model_config


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    variant = arg or "default"
    if variant not in ("default", "smoke", "paper"):
        raise ValueError(f"unknown variant {variant!r} (default, smoke, paper)")
    c = default_model_config()  # data, augment, model, loss, post
    c.dataset = ""  # a dataset folder (orchard.dataset layout)
    # Pretrained image-branch weights (`freshnet_jax.model.save_image_branch`'s msgpack), set
    # into every member before training; "" trains the image branch from scratch.
    c.image_weights = ""
    c.seed = 0  # data order; also the default member seed
    c.train_occlusion_limit = 0.95
    c.test_occlusion_limit = 0.85
    # Labels with more of the fruit outside the image than this are left out of the test (and
    # validation) ground truth like those over the occlusion limit; 1.0 (none) is the paper's.
    c.test_truncation_limit = 1.0
    c.eval_split = "val"  # the split that picks each member's best checkpoint
    c.max_steps = 20_000
    c.optimizer = ml_collections.ConfigDict(
        dict(name="adamw", learning_rate=2e-3, warmup_steps=500, final_lr_fraction=0.01,
             b1=0.9, b2=0.999, weight_decay=1e-4, clip_norm=10.0)
    )  # fmt: skip
    # 2e-3 against 1e-3, 2,500 steps, seed 2 (README, "The boxes' roll" and "More data, and the
    # test-time flip"): test neutral F1 0.847 against 0.805 on the 8-tree exact views (flip test
    # on), 0.852 against 0.808 on 24 trees (off).
    c.log_every_steps = 50
    c.eval_every_steps = 1000
    c.checkpoint_every_steps = 1000
    c.keep_checkpoints = 2
    c.sweep = ml_collections.ConfigDict(dict(members=[]))
    c.sweep_index = -1  # >= 0: train only that member of sweep.members
    if variant == "smoke":
        c.data.update(num_points=256, image_size=(24, 32), max_labels=8, batch_size=2)
        c.model.update(
            point_channels=8, sa_centers=(32, 16, 8), sa_neighbors=(8, 4, 4),
            sa_channels=((8, 8), (8, 16), (16, 16)), fp_channels=(16, 8),
            image_channels=(8, 8), image_strides=(2, 1), image_groups=2, head_channels=8,
        )  # fmt: skip
        c.data.source_size = (48, 64)
        c.model.refine.update(
            patch_px=8, channels=(8, 8), strides=(2, 2), groups=2, hidden=8, max_proposals=4,
            train_candidates=4,
        )  # fmt: skip
        c.post.update(score_threshold=0.0, pre_nms_topk=16, max_detections=8)  # detects at once
        c.post.flip_test = False  # half the inference (tests/test_freshnet_train.py runs it)
        c.max_steps = 6
        c.optimizer.warmup_steps = 2
        c.log_every_steps = 1
        c.eval_every_steps = 3
        c.checkpoint_every_steps = 3
    elif variant == "paper":
        c.optimizer.learning_rate = 1e-3
        c.data.batch_size = 16
        c.max_steps = 30_000
        c.optimizer.warmup_steps = 1000
        c.eval_every_steps = 2000
        c.checkpoint_every_steps = 2000
    return c
