r"""Labelling speed and occlusion accuracy of the annotation pipeline (orchard.build).

  python -m benchmarks.labels --orchard=ORCHARD_DIR --splat=SPLAT_PLY [--photos=20] [--views=20] \
      [--set labels.depth_tolerance_m=0.01 ...]
  python -m benchmarks.labels --orchard=ORCHARD_DIR --mesh-splat   # the near-perfect splat

Prints labels per second with each occlusion method on the orchard's photos ('paper'; 'ours'
with the ellipsoid silhouette and 'ours/gaussians' with the fruit's own Gaussians, each with the
depth test on expected, median and surface depths: suffixes '', '/MD', '/SD' (--depth-modes);
'ours/gaussians/share' with the weight-share test),
orbit views rendered (RGB + depth + labels) per second, and the
occlusion report of each against the orchard's exact truth (visibility.jsonl): mae, bias
(percentage points) and the mean estimate on truly unoccluded fruits; and 'truth-silhouette',
the floor the splat sets: the true fruit meshes' silhouettes and depths in the same depth test
on the same labels. The suffix '/colour' marks the runs with the photo's colours moving the
depth test's edges (`labels.colour_refine`, on by default; off in the runs without it). The
annotations are
simulated on the splat's dense point cloud, as the dataset build does. With --mesh-splat the
splat is built from the orchard's meshes (orchard.mesh_splat), which isolates the labelling
from the reconstruction's errors.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time

import jax.numpy as jnp
import ml_collections
import numpy as np

from benchmarks import add_set_argument, parse_sets
from gsplat_jax.camera import Camera
from gsplat_jax.io import colmap, ply
from gsplat_jax.io import scene as scene_io
from orchard import annotations as ann
from orchard import build, labels, occlusion, tree_splats, views


def _mesh_splat(orchard_dir: pathlib.Path):
    from orchard import mesh_splat, synthetic

    return mesh_splat.mesh_to_gaussians(*synthetic.load_world(orchard_dir))


def _truth_silhouettes(orchard_dir, splat, names, cams, images, keys, config) -> dict:
    """The floor the splat sets: the true fruit meshes' silhouettes and exact depths in the
    same test against the splat's render (and the photos `images` where `config.colour_refine`),
    on the labels `keys` {(image, fruit id)}."""
    from orchard import synthetic, synthetic_render

    renderer = synthetic_render.Renderer(*synthetic.load_world(orchard_dir))
    truth = build.read_truth(orchard_dir)
    est, tru = [], []
    for name, cam, image in zip(names, cams, images, strict=True):
        fids, sils = [], []
        for fid in sorted(fid for n, fid in keys if n == name):
            res = renderer.fruit_depth(fid, cam.K, cam.cam_from_world, cam.width, cam.height)
            if res is not None:  # the benchmark's float32 camera can miss an edge pixel
                (x0, y0, _, _), depth = res
                fids.append(fid)
                sils.append(occlusion.Silhouette(x0, y0, np.isfinite(depth), depth))
        sd = occlusion.scene_depth(splat, cam, config, image=image)
        occ, *_ = occlusion.rates(sils, sd, config)
        est += occ.tolist()
        tru += [truth[(name, fid)] for fid in fids]
    return occlusion.occlusion_report(np.asarray(est), np.asarray(tru))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--orchard", required=True)
    p.add_argument("--splat", default="")
    p.add_argument("--mesh-splat", action="store_true")
    p.add_argument("--photos", type=int, default=20)
    p.add_argument("--views", type=int, default=20)
    p.add_argument("--num-points", type=int, default=2_000_000)
    p.add_argument(
        "--depth-modes",
        default="ED,MD,SD",
        help="depths of the depth test to compare (labels.depth_mode)",
    )
    add_set_argument(p, "build config")
    args = p.parse_args()
    orchard_dir = pathlib.Path(args.orchard)
    config = build.default_config()
    config.annotations.num_points = args.num_points
    config.update_from_flattened_dict(parse_sets(args.set))
    if args.mesh_splat:
        t0 = time.perf_counter()
        splat = _mesh_splat(orchard_dir)
        print(f"mesh splat: {splat.capacity} Gaussians in {time.perf_counter() - t0:.1f} s")
    elif args.splat:
        splat = ply.read_ply(args.splat)
    else:
        p.error("give --splat=PLY or --mesh-splat")
    scene = colmap.load_colmap(orchard_dir, test_every=0)
    trees = ann.read_trees(orchard_dir / "trees.json")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        clouds = build.load_annotations(config, orchard_dir, splat, trees, pathlib.Path(tmp))
        print(f"annotations: {len(clouds)} fruits in {time.perf_counter() - t0:.1f} s")
    fruits = labels.prepare_fruits(clouds, splat, config=config.labels)
    truth = build.read_truth(orchard_dir)
    step = max(1, scene.num_images // args.photos)
    idx = list(range(0, scene.num_images, step))[: args.photos]
    cams = scene_io.cameras(scene, idx)
    names = [pathlib.Path(scene.names[i]).name for i in idx]
    images = scene_io.load_images(scene, idx)

    results = {}
    modes = args.depth_modes.split(",")
    variants = [
        (m, sil, "depth", d, colour)
        for d in modes
        for m, sil, colour in [
            ("paper", "ellipsoid", False),
            ("ours", "ellipsoid", False),
            ("ours", "ellipsoid", True),
            ("ours", "gaussians", False),
        ]
    ]
    variants += [("ours", "gaussians", "share", "ED", False)]
    labelled = set()  # (image, fruit id) of the default labels with a truth
    for method, silhouette, visibility, depth_mode, colour in variants:
        cfg = ml_collections.ConfigDict(config.labels.to_dict())
        cfg.method, cfg.silhouette = method, silhouette
        cfg.visibility, cfg.depth_mode, cfg.colour_refine = visibility, depth_mode, colour
        variant = method + ("/gaussians" if method == "ours" and silhouette == "gaussians" else "")
        variant += "" if visibility == "depth" else f"/{visibility}"
        variant += "" if depth_mode == "ED" else f"/{depth_mode}"
        variant += "/colour" if colour else ""
        # Warm-up: every photo once untimed, since the renders compile a program per buffer
        # size a photo needs (~4 s each), which the timed pass would otherwise count.
        for cam, image in zip(cams, images, strict=True):
            sd = occlusion.scene_depth(splat, cam, cfg, fruits.owner, image=image)
            labels.image_labels(fruits, cam, sd, cfg)
        keys = ("method", "silhouette", "visibility", "depth_mode", "colour_refine")
        is_default = all(cfg[k] == config.labels[k] for k in keys)
        est, tru, count, t0 = [], [], 0, time.perf_counter()
        for name, cam, image in zip(names, cams, images, strict=True):
            sd = occlusion.scene_depth(splat, cam, cfg, fruits.owner, image=image)
            lab = labels.image_labels(fruits, cam, sd, cfg)
            count += len(lab)
            for fid, occ in zip(lab.fruit_id.tolist(), lab.occlusion.tolist(), strict=True):
                if (name, fid) in truth:
                    est.append(occ)
                    tru.append(truth[(name, fid)])
                    if is_default:
                        labelled.add((name, fid))
        seconds = time.perf_counter() - t0
        report = occlusion.occlusion_report(np.asarray(est), np.asarray(tru))
        results[variant] = report
        print(f"{variant:22s}: {count} labels on {len(cams)} photos in {seconds:.1f} s "
              f"({count / seconds:.1f} labels/s, {seconds / len(cams):.2f} s/photo); "
              f"{_summary(report)}")  # fmt: skip
    if not labelled:
        print(f"truth-silhouette: needs {config.labels.depth_mode} in --depth-modes")
    for colour in (False, True) if labelled else ():
        cfg = ml_collections.ConfigDict(config.labels.to_dict())
        cfg.colour_refine = colour
        variant = f"truth-silhouette/{cfg.depth_mode}" + ("/colour" if colour else "")
        results[variant] = _truth_silhouettes(
            orchard_dir, splat, names, cams, images, labelled, cfg
        )
        print(f"{variant:22s}: the true meshes' silhouettes; {_summary(results[variant])}")

    tree = trees[0]
    gs = tree_splats.tree_gaussians(splat, tree, keep_capacity=True)
    orbit = ml_collections.ConfigDict(config.orbit.to_dict())  # --set orbit.* applies
    orbit.height_steps, orbit.roll_steps, orbit.pitch_steps, orbit.distance_steps = 1, 1, 1, 1
    orbit.yaw_steps, orbit.scale = args.views, 0.25
    poses, K, width, height = views.orbit_cameras(tree.center, orbit)
    t0, count = None, 0
    for k, pose in enumerate(poses):
        if k == 1:
            t0 = time.perf_counter()  # the first view compiles
        cam = Camera(jnp.asarray(K, jnp.float32), jnp.asarray(pose, jnp.float32), width, height)
        sd = occlusion.scene_depth(gs, cam, config.labels, fruits.owner, rgb=True)  # as the build
        count += len(labels.image_labels(fruits, cam, sd, config.labels))
    seconds = time.perf_counter() - t0
    print(f"orbit views: {len(poses) - 1} views of {width}x{height} in {seconds:.1f} s "
          f"({(len(poses) - 1) / seconds:.2f} views/s with labels)")  # fmt: skip
    print(json.dumps(results, indent=1))


def _summary(report: dict) -> str:
    return (f"mae {report['mae']:.2f}, bias {report['bias']:+.2f}, mean on unoccluded "
            f"{report['mean_on_unoccluded']:.2f}% (n={report['n_labels']}, "
            f"{report['n_unoccluded']} unoccluded)")  # fmt: skip


if __name__ == "__main__":
    main()
