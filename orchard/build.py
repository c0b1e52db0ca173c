"""Builds the labelled datasets of a scene from its trained splat and one 3D annotation per fruit
(paper sections 2.1.3-2.1.4 and 2.3; issue 5).

Inputs: a scene folder (`images/`, `sparse/0/`, `trees.json`; for the synthetic orchard also its
truth `annotations.json` + meshes and `visibility.jsonl`), the trained splat (Inria PLY), and
the 3D annotations: simulated from the splat's dense point cloud and the synthetic truth
(`orchard.annotator`), or a user's annotation folder (`orchard.annotations.read_fruit_clouds`)
or the authors' one-PLY-per-fruit layout (`import_fruit_folder`). Outputs, all under OUT:

  dense_cloud.ply        the splat's dense point cloud (simulated annotations only)
  annotations3d/         the 3D annotations actually used (one per fruit)
  trees/tree_ID.ply      per-tree splats
  original/              dataset of the photos: one masked image per tree present, optionally
                         cut into patches (`config.patches`)
  rendered/              dataset of the orbit views around every tree, from the tree's splat
  occlusion_report.json  with the truth (synthetic scenes): both occlusion methods against
  occlusion_scatter.png  the exact rates, on the labels of the whole photos
  stats/SOURCE/          statistics and figures of each dataset (orchard.dataset_stats)
  build.json             counts, timings and the annotation effort
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
import time

import jax.numpy as jnp
import ml_collections
import numpy as np
from absl import logging

from gsplat_jax import pointcloud, rendering
from gsplat_jax.camera import Camera
from gsplat_jax.io import atomic, colmap, ply
from gsplat_jax.io import scene as scene_io
from gsplat_jax.progress import ProgressBar
from orchard import annotations as ann
from orchard import annotator, dataset_stats, labels, masking, occlusion, tree_splats, views
from orchard.dataset import DatasetWriter, read_dataset

SOURCES = ("simulate", "clouds", "paper_ply")


def default_config() -> ml_collections.ConfigDict:
    """Every setting of the dataset build (configs/build_dataset.py embeds and varies it)."""
    c = ml_collections.ConfigDict()
    c.orchard = ""  # the scene: images/, sparse/0/, trees.json (+ the synthetic truth)
    c.splat = ""  # the trained splat, Inria PLY
    c.downscale = 1  # of the photos
    c.annotations = dict(
        source="simulate",  # or "clouds" (our folder format), "paper_ply" (the authors')
        path="",  # the folder for "clouds" / "paper_ply"
        num_points=2_000_000,  # dense cloud of the splat inside the tree boxes
        seed=0,
        tolerance_m=0.005,
        min_points=50,
    )
    c.labels = occlusion.default_config()
    c.masking = masking.default_config()
    # Patches of the photos (paper: 4 x 5 patches of 1300 px); size 0 keeps whole photos.
    c.patches = dict(rows=1, cols=1, size=0)
    c.original = True
    c.rendered = True
    c.orbit = views.default_config()
    # Depth of the splat in every depth image and in the per-tree masking: 'SD', the surface
    # depth (where the ray enters the Gaussian at which the transmittance falls to 0.5, seen
    # as a solid: gsplat_jax.rasterize), 'MD', the median depth (that Gaussian's centre), or
    # 'ED', the expected depth (alpha-weighted mean of the centres' depths, which blends a
    # fruit with what is behind its edges). On the default orchard's photos, rendered minus
    # exact depth on fruit pixels (benchmarks/depth): SD median +9.4 mm (p10 -3.1, p90 +22.6;
    # 48% within 10 mm), MD +21.7 (p90 +34.8; 8%), ED +37.9 (p90 +372). The occlusion tests
    # of the labels have their own setting, labels.depth_mode.
    c.depth_mode = "SD"
    return c


def trees_by_split(trees) -> dict:
    """{split: [tree ids]} of tree boxes, every split of annotations.SPLITS present."""
    out = {s: [] for s in ann.SPLITS}
    for t in trees:
        out[t.split].append(int(t.id))
    return out


def load_annotations(config, scene_dir: pathlib.Path, splat, trees, out: pathlib.Path):
    """The 3D annotations (list[FruitCloud]) of `config.annotations`, written to
    out/annotations3d; for simulated ones also out/dense_cloud.ply."""
    a = config.annotations
    if a.source == "simulate":
        in_trees = np.zeros(splat.capacity, bool)
        means = np.asarray(splat.means)
        for t in trees:
            in_trees |= pointcloud.in_box(means, t.center, t.size, t.rotation)
        crop = dataclasses.replace(splat, alive=jnp.asarray(np.asarray(splat.alive) & in_trees))
        cloud = pointcloud.sample_points(crop, int(a.num_points), seed=int(a.seed))
        pointcloud.write_point_cloud(out / "dense_cloud.ply", cloud)
        truth = ann.read_annotations(scene_dir / "annotations.json")
        skipped: dict = {}
        clouds = annotator.simulate_annotations(
            cloud,
            truth,
            scene_dir,
            annotator.AnnotatorConfig(
                tolerance_m=float(a.tolerance_m), min_points=int(a.min_points), seed=int(a.seed)
            ),
            skipped=skipped,
        )
        logging.info("annotator: %d fruits annotated, %d skipped", len(clouds), len(skipped))
    elif a.source == "clouds":
        clouds = ann.read_fruit_clouds(a.path, trees)
    elif a.source == "paper_ply":
        clouds = ann.import_fruit_folder(a.path, trees)
    else:
        raise ValueError(f"annotations.source must be one of {SOURCES}, got {a.source!r}")
    if not clouds:
        raise ValueError(f"{scene_dir}: no fruit annotations (source {a.source!r})")
    ann.write_fruit_clouds(out / "annotations3d", clouds, trees)
    return clouds


def _box_in_view(tree, camera: Camera) -> bool:
    """Whether any part of a tree box may be in the camera's view (corners in front and their
    projected bounds overlapping the image)."""
    corners = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
    world = tree.center + (corners * tree.size) @ np.asarray(tree.rotation).T
    pose, K = np.asarray(camera.cam_from_world, np.float64), np.asarray(camera.K, np.float64)
    cam = world @ pose[:3, :3].T + pose[:3, 3]
    if np.all(cam[:, 2] <= 0.01):
        return False
    z = np.maximum(cam[:, 2], 0.01)
    u, v = K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]
    return bool(
        u.max() >= 0 and u.min() <= camera.width and v.max() >= 0 and v.min() <= camera.height
    )


def _check_depth_mode(config) -> str:
    return occlusion.check_depth_mode(config.depth_mode, "depth_mode")


def _render_depth(gaussians, camera: Camera, mode: str):
    """(depth [H, W] of render mode `mode` ('SD', 'MD' or 'ED'), alpha [H, W]) of a splat."""
    depth, alpha, _ = rendering.render(gaussians, camera, render_mode=mode)
    return np.asarray(depth[..., 0], np.float32), np.asarray(alpha[..., 0], np.float32)


def _full_depth(splat, camera: Camera, sd, mode: str, labels_config) -> np.ndarray:
    """[H, W] the full splat's depth for the per-tree masking (inf where nothing is seen):
    the labels' scene depth `sd` when it is of the same mode."""
    if mode == labels_config.depth_mode:
        return sd.depth
    depth, _ = _render_depth(splat, camera, mode)
    return np.where(depth > 0, depth, np.inf)


PATCH_SUFFIX = re.compile(r"_p\d{2,}$")


def origin_unit(origin: str) -> str:
    """The photo (or view) a sample comes from: its `Sample.origin` without the patch suffix
    (`_photo_cameras`), so that overlapping patches of one photo count as one unit."""
    return PATCH_SUFFIX.sub("", origin)


def _photo_cameras(camera: Camera, patches) -> list[tuple[str, Camera, tuple]]:
    """(suffix, camera, (x0, y0, size) or None) of the whole photo or of each patch."""
    if int(patches.size) <= 0:
        return [("", camera, None)]
    corners = views.patch_grid(camera.width, camera.height, patches.rows, patches.cols,
                               patches.size)  # fmt: skip
    return [
        (f"_p{k:02d}", views.patch_camera(camera, x0, y0, patches.size), (x0, y0, patches.size))
        for k, (x0, y0) in enumerate(corners)
    ]


def build_original(config, scene, splat, fruits, trees, tree_gs, out: pathlib.Path, truth=None):
    """The dataset of masked (and patched) photos; with `truth` ({(image, fruit_id): rate}),
    also the occlusion estimates of both methods on whole photos for the report."""
    trees_by_id = {int(t.id): t for t in trees}
    split_of = {int(t.id): t.split for t in trees}
    other = "paper" if config.labels.method == "ours" else "ours"
    other_cfg = ml_collections.ConfigDict(config.labels.to_dict())
    other_cfg.method = other
    estimates = {config.labels.method: [], other: [], "truth": []}
    mode = _check_depth_mode(config)
    images = scene_io.load_images(scene)
    cams = scene_io.cameras(scene)
    bar = ProgressBar(len(cams))
    with DatasetWriter(out, "original", "original", config.to_dict(),
                       trees_by_split(trees)) as writer:  # fmt: skip
        for i, (name, photo_cam, image) in enumerate(zip(scene.names, cams, images, strict=True)):
            stem = pathlib.Path(name).stem
            for suffix, cam, patch in _photo_cameras(photo_cam, config.patches):
                img = image if patch is None else views.crop_image(image, *patch)
                sd = occlusion.scene_depth(splat, cam, config.labels, fruits.owner, image=img)
                lab = labels.image_labels(fruits, cam, sd, config.labels)
                if truth is not None and patch is None and len(lab):
                    alt = labels.image_labels(fruits, cam, sd, other_cfg)
                    alt_occ = dict(zip(alt.fruit_id.tolist(), alt.occlusion.tolist(), strict=True))
                    for fid, occ in zip(lab.fruit_id.tolist(), lab.occlusion.tolist(), strict=True):
                        key = (pathlib.Path(name).name, int(fid))
                        if key in truth and fid in alt_occ:
                            estimates[config.labels.method].append(occ)
                            estimates[other].append(alt_occ[fid])
                            estimates["truth"].append(truth[key])
                renders = {
                    tid: _render_depth(gs, cam, mode)
                    for tid, gs in tree_gs.items()
                    if _box_in_view(trees_by_id[tid], cam)
                }
                full = _full_depth(splat, cam, sd, mode, config.labels)
                for ti in masking.split_by_tree(img, full, renders, config.masking):
                    writer.add(
                        f"{stem}{suffix}_t{ti.tree:02d}", split_of[ti.tree], ti.tree, "original",
                        ti.image, ti.depth, np.asarray(cam.K), np.asarray(cam.cam_from_world),
                        lab.select(lab.tree == ti.tree), origin=f"{name}{suffix}",
                    )  # fmt: skip
            bar.update(i + 1, stage="original photos")
    bar.close()
    return estimates


def orbit_jobs(trees, orbit) -> list[tuple]:
    """Every orbit view of the rendered dataset: (tree box, view index k, sample id
    't{tree:02d}_v{k:05d}', cam_from_world [4, 4], K [3, 3], width, height), tree by tree
    (`views.orbit_cameras` around each box centre)."""
    jobs = []
    for t in trees:
        poses, K, width, height = views.orbit_cameras(t.center, orbit)
        jobs += [
            (t, k, f"t{int(t.id):02d}_v{k:05d}", pose, K, width, height)
            for k, pose in enumerate(poses)
        ]
    return jobs


def build_rendered(config, fruits, trees, tree_gs, out: pathlib.Path) -> None:
    """The dataset of orbit views around every tree, rendered from the tree's splat."""
    mode = _check_depth_mode(config)
    one_render = mode == config.labels.depth_mode and (
        config.masking.alpha_threshold >= config.labels.scene_min_alpha
    )
    jobs = orbit_jobs(trees, config.orbit)
    bar = ProgressBar(len(jobs))
    with DatasetWriter(out, "rendered", "rendered", config.to_dict(),
                       trees_by_split(trees)) as writer:  # fmt: skip
        for j, (t, k, sample_id, pose, K, width, height) in enumerate(jobs):
            tid = int(t.id)
            cam = Camera(jnp.asarray(K, jnp.float32), jnp.asarray(pose, jnp.float32), width, height)
            # Image, depth and labels from one render where the labels' depth is the image's
            # (same mode; no pixel the masking threshold keeps lost to scene_min_alpha).
            if one_render:
                sd = occlusion.scene_depth(tree_gs[tid], cam, config.labels, fruits.owner, rgb=True)
                rgb = sd.rgb
                depth = np.where(np.isfinite(sd.depth), sd.depth, 0.0)
                alpha = sd.alpha
            else:
                img, alpha, _ = rendering.render(tree_gs[tid], cam, render_mode="RGB+" + mode)
                rgb, depth, alpha = np.asarray(img[..., :3]), np.asarray(img[..., 3]), alpha[..., 0]
                sd = occlusion.scene_depth(tree_gs[tid], cam, config.labels, fruits.owner)
            depth = np.where(np.asarray(alpha) >= config.masking.alpha_threshold, depth, 0.0)
            lab = labels.image_labels(fruits, cam, sd, config.labels)
            writer.add(
                sample_id, t.split, tid, "rendered", scene_io.to_uint8(rgb), depth,
                K, pose, lab.select(lab.tree == tid), origin=f"tree {tid} view {k}",
            )  # fmt: skip
            bar.update(j + 1, stage="orbit views")
    bar.close()


def read_truth(scene_dir: pathlib.Path) -> dict | None:
    """{(image file name, fruit id): true occlusion} of a synthetic scene (visibility.jsonl),
    or None for a scene without truth."""
    path = scene_dir / "visibility.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {
        (pathlib.Path(r["image"]).name, int(r["fruit_id"])): float(r["occlusion"]) for r in rows
    }


def build_datasets(config, out) -> dict:
    """Runs the whole build into `out` (see the module docstring); returns the build summary."""
    _check_depth_mode(config)  # both depth settings before any work
    occlusion.check_depth_mode(config.labels.depth_mode, "labels.depth_mode")
    report = config.annotations.source == "simulate" and config.original
    if config.labels.method == "ours" or report:  # the report computes both methods
        occlusion.check_silhouette(config.labels)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene_dir = pathlib.Path(config.orchard)
    timings = {}
    t0 = time.perf_counter()
    scene = colmap.load_colmap(scene_dir, downscale=int(config.downscale), test_every=0)
    trees_path = scene_dir / "trees.json"
    if not trees_path.exists():
        raise ValueError(f"{scene_dir}: no trees.json (the tree boxes and their splits)")
    trees = ann.read_trees(trees_path)
    splat = ply.read_ply(config.splat)
    timings["load_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    clouds = load_annotations(config, scene_dir, splat, trees, out)
    # The fruits' own Gaussians (and the owner channels of every render) only where a
    # silhouette is made of them: the ellipsoid and the paper's point discs need neither.
    own = config.labels.silhouette == "gaussians"
    fruits = labels.prepare_fruits(clouds, splat if own else None, config=config.labels)
    tree_splats.write_tree_splats(splat, trees, out / "trees")
    tree_gs = {int(t.id): tree_splats.tree_gaussians(splat, t, keep_capacity=True) for t in trees}
    timings["annotations_s"] = time.perf_counter() - t0

    summary = dict(num_annotations=len(clouds))
    truth = read_truth(scene_dir) if report else None
    if config.original:
        t0 = time.perf_counter()
        estimates = build_original(config, scene, splat, fruits, trees, tree_gs,
                                   out / "original", truth)  # fmt: skip
        timings["original_s"] = time.perf_counter() - t0
        if truth is not None and estimates["truth"]:
            reports = {
                m: occlusion.occlusion_report(
                    np.asarray(estimates[m]), np.asarray(estimates["truth"])
                )
                for m in occlusion.METHODS
            }
            occlusion.write_report(out / "occlusion_report.json", reports)
            occlusion.write_scatter(out / "occlusion_scatter.png", {
                m: (np.asarray(estimates[m]), np.asarray(estimates["truth"]))
                for m in occlusion.METHODS
            })  # fmt: skip
            summary["occlusion_report"] = reports
    if config.rendered:
        t0 = time.perf_counter()
        build_rendered(config, fruits, trees, tree_gs, out / "rendered")
        timings["rendered_s"] = time.perf_counter() - t0
    for source in ("original", "rendered"):
        if (out / source / "dataset.json").exists():
            stats = dataset_stats.write_statistics(
                read_dataset(out / source), out / "stats" / source, num_annotations=len(clouds)
            )
            summary[source] = stats["total"]
    summary["timings"] = {k: round(v, 2) for k, v in timings.items()}
    atomic.write_json(out / "build.json", summary, indent=2, sort_keys=True)
    return summary
