r"""Procedural synthetic orchard with exact ground truth (the project's built-in data).

  python -m experiments.make_orchard --config=configs/orchard.py --workdir=runs/orchard
  python -m experiments.make_orchard --config=configs/orchard.py:smoke --workdir=/tmp/orchard_smoke
  python -m experiments.make_orchard --config=configs/orchard.py:paper --workdir=runs/orchard_paper
  python -m experiments.make_orchard --config=configs/orchard.py:paper,width=3024 --workdir=DIR

Variants (after ':', comma separated): `smoke` (2 trees, 8 photos at 240x160, fewer leaves:
seconds), `paper` (13 trees, 367 photos like the paper's data set, by default at a quarter of
the paper's 6048x4024 resolution), and `width=N` (any variant: photo width, height kept at the
paper's aspect ratio). Any field can be overridden with --config.x=y; every count and range
lives here. Distances are metres, angles degrees, colours linear RGB in [0, 1].
"""

from __future__ import annotations

import ml_collections

LEAF_GREENS = (
    (0.16, 0.32, 0.09),
    (0.21, 0.39, 0.11),
    (0.29, 0.44, 0.13),
    (0.13, 0.27, 0.11),
    (0.25, 0.35, 0.09),
    (0.19, 0.36, 0.16),
)


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """Returns the orchard config; `arg` is the variant text after ':' (see module docstring)."""
    tokens = [t.strip() for t in (arg or "").split(",") if t.strip()]
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.variant = ",".join(tokens) or "default"

    config.world = ml_collections.ConfigDict()
    w = config.world
    w.num_trees = 5
    w.tree_spacing_m = 1.0
    w.row_spacing_m = 3.5

    w.tree = dict(
        height_m=(2.6, 3.2),
        trunk_radius_m=(0.035, 0.05),
        top_radius_m=0.006,
        lean_deg=3.0,
        leader_segments=14,
        leader_wobble_m=0.01,
        first_branch_m=(0.55, 0.8),
        branches=(22, 30),
        branch_length_bottom_m=(0.5, 0.68),
        branch_length_top_m=(0.12, 0.22),
        branch_length_jitter=0.2,
        branch_elevation_deg=(-10.0, 30.0),
        branch_droop_deg=(10.0, 50.0),
        branch_radius_ratio=(0.3, 0.5),
        branch_tip_radius_m=0.0025,
        branch_segments=7,
        row_reach=0.75,
        twigs_per_branch=(2, 5),
        twig_length_m=(0.06, 0.2),
        twig_angle_deg=(35.0, 75.0),
        tube_sides=8,
        bark_rgb=(0.34, 0.27, 0.21),
        bark_rgb_jitter=0.04,
    )
    w.leaves = dict(
        per_tree=4000,
        length_m=(0.055, 0.09),
        width_ratio=(0.42, 0.55),
        petiole_m=(0.008, 0.02),
        offset_m=0.03,
        fold=(0.05, 0.45),
        curl=(-0.05, 0.2),
        up_bias=1.2,
        greens=LEAF_GREENS,
        colour_jitter=0.06,
        # October: some leaves turn yellow.
        autumn_fraction=0.08,
        autumn_greens=((0.55, 0.52, 0.14), (0.62, 0.48, 0.12), (0.45, 0.48, 0.12)),
        leader_weight=0.5,
        twig_weight=1.6,
        min_height_m=0.45,
    )
    w.fruits = dict(
        per_tree=(14, 22),
        diameter_m=(0.06, 0.09),
        flatten=(0.8, 0.95),
        calyx_depth=(0.12, 0.22),
        calyx_width=(0.28, 0.42),
        stem_depth=(0.22, 0.38),
        stem_width=(0.3, 0.45),
        cone=(-0.1, 0.02),
        lobes=(0.0, 0.035),
        rings=26,
        sectors=36,
        stem_length_m=(0.015, 0.03),
        stem_radius_m=(0.0012, 0.0018),
        stem_bend_m=0.006,
        # Where fruits hang: fraction placed on the inner half of branches (inside the canopy).
        inside_fraction=0.45,
        carrier_weights=dict(branch=1.0, twig=0.5, leader=0.3),
        # Axis (centre -> calyx): tilted from straight down towards the outside of the tree by
        # |N(mean, std)|, rotated about the vertical by N(0, azimuth_std); a fraction is uniform.
        tilt_mean_deg=30.0,
        tilt_std_deg=35.0,
        azimuth_std_deg=45.0,
        random_axis_fraction=0.12,
        varieties=dict(red=0.45, bicolour=0.3, yellow=0.15, green=0.1),
        cell_margin_m=0.02,
        min_height_m=0.4,
        clearance_m=0.003,
        max_tries=300,
    )
    w.posts = dict(
        enabled=True,
        every_trees=5,
        width_m=0.08,
        height_m=3.2,
        wire_heights_m=(0.9, 1.7, 2.6),
        wire_radius_m=0.0015,
        wire_offset_m=0.05,
        stakes=True,
        stake_height_m=2.5,
        stake_radius_m=0.011,
        stake_offset_m=(0.03, -0.035),
    )
    w.ground = dict(half_size_m=60.0, strip_half_width_m=0.6)
    # Neighbouring rows: lighter trees with unannotated fruit ('other' in the instance buffer).
    w.backdrop = dict(
        rows_per_side=2,
        extra_length_m=8.0,
        branches=(12, 18),
        twigs_per_branch=(1, 3),
        leaves_per_tree=900,
        leaf_scale=1.4,
        fruits_per_tree=(0, 5),
        jitter_m=0.12,
    )

    config.render = dict(
        sun_elevation_deg=42.0,
        sun_azimuth_deg=35.0,
        sun_intensity=0.6,
        ambient=0.62,
        ground_bounce=0.25,
        shadows=True,
        leaf_translucency=0.3,
        # Anti-aliasing: supersample^2 samples at edge pixels (about 4x slower at 2).
        supersample=1,
        exposure=1.3,
        chunk_rays=1 << 18,
    )

    config.capture = dict(
        num_photos=80,
        width=600,
        height=400,
        focal_mm=24.0,
        sensor_width_mm=35.9,
        # Walk around the row (a stadium-shaped loop at distance_m from the tree line) once per
        # height; `arc` is the part of the loop walked (fractions of the loop, 0 = middle of the
        # -y side, counter-clockwise); turn_weight > 1 puts photos closer together round the ends.
        distance_m=2.0,
        turn_weight=1.4,
        distance_jitter_m=0.15,
        position_jitter_m=0.05,
        heights_m=(1.0, 2.0),
        # The view's elevation at each height: > 0 looks up (world z up; the orbit views'
        # `views` pitch is the other way round, > 0 looking down at the tree).
        pitch_deg=(8.0, -12.0),
        # Yaw (from facing the row) and pitch swing smoothly along each loop, so that
        # neighbouring photos overlap: yaw = yaw_swing sin(2 pi c f), pitch = pitch_deg[level] +
        # pitch_swing cos(2 pi c f) for c = swing_cycles and f the fraction of the loop, plus
        # uniform jitter.
        yaw_swing_deg=10.0,
        pitch_swing_deg=6.0,
        swing_cycles=3.0,
        yaw_jitter_deg=3.0,
        pitch_jitter_deg=3.0,
        roll_jitter_deg=2.0,
        arc=(0.0, 1.0),
    )
    # COLMAP model: points sampled on the surfaces seen through random pixels of each photo (up
    # to max_depth_m), observed in every photo that sees them unoccluded (within the tolerance).
    config.colmap = dict(
        points_per_image=300, min_track_length=2, depth_tolerance_m=0.003, max_depth_m=30.0
    )
    config.output = dict(
        write_depth=True,
        write_instances=True,
        montage_photos=12,
        montage_columns=4,
        thumb_width=320,
    )
    config.run_sfm = False
    # Real SfM on the photos (pycolmap), aligned to the truth: see orchard/synthetic_sfm.py.
    config.sfm = dict(
        max_num_features=8192,
        peak_threshold=0.004,
        guided_matching=True,
        fix_intrinsics=True,
        min_num_matches=15,
        init_min_num_inliers=100,
        init_min_tri_angle_deg=16.0,
        abs_pose_min_num_inliers=20,
        max_pose_error_m=0.05,
        num_threads=2,
    )

    for token in tokens:
        if token == "smoke":
            _smoke(config)
        elif token == "paper":
            _paper(config)
        elif token.startswith("width="):
            _resize(config, int(token.split("=", 1)[1]))
        else:
            raise ValueError(f"unknown orchard config variant {token!r} in {arg!r}")
    return config


def _smoke(config: ml_collections.ConfigDict) -> None:
    w = config.world
    w.num_trees = 2
    w.tree.branches = (10, 14)
    w.tree.twigs_per_branch = (1, 3)
    w.leaves.per_tree = 1500
    w.fruits.per_tree = (5, 8)
    w.fruits.rings = 14
    w.fruits.sectors = 18
    w.backdrop.rows_per_side = 1
    w.backdrop.extra_length_m = 3.0
    w.backdrop.branches = (6, 8)
    w.backdrop.leaves_per_tree = 250
    c = config.capture
    c.num_photos = 8
    c.width, c.height = 240, 160
    c.heights_m = (1.4,)
    c.pitch_deg = (0.0,)
    c.yaw_swing_deg = 5.0
    c.pitch_swing_deg = 3.0
    c.swing_cycles = 0.5
    c.arc = (-0.06, 0.06)
    config.colmap.points_per_image = 100
    config.output.montage_photos = 8
    config.output.thumb_width = 160
    # Tiny photos hold few features: let SfM start from, and add, weaker views.
    s = config.sfm
    s.min_num_matches, s.init_min_num_inliers, s.abs_pose_min_num_inliers = 10, 20, 12
    s.init_min_tri_angle_deg = 3.0


def _paper(config: ml_collections.ConfigDict) -> None:
    config.world.num_trees = 13
    config.world.posts.every_trees = 4
    config.capture.num_photos = 367
    config.capture.heights_m = (0.9, 1.6, 2.3)
    config.capture.pitch_deg = (12.0, 0.0, -15.0)
    config.capture.swing_cycles = 8.0
    _resize(config, 1512)
    config.colmap.points_per_image = 400


def _resize(config: ml_collections.ConfigDict, width: int) -> None:
    config.capture.width = int(width)
    config.capture.height = int(round(width * 4024 / 6048))
