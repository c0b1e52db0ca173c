"""The orbit views of a synthetic orchard rendered exactly and labelled from its truth.

`build_truth_views` writes the dataset `build.build_rendered` writes (the same orbit grid around
the same tree origins, the same sample ids, splits by tree), but each view is the exact ray-cast
render of its tree alone (`synthetic_render.Renderer.render(..., tree=t)`: the ground, posts and
other trees are transparent, as outside a tree's own splat; black, no depth where a ray hits
nothing) and its labels come from the world's truth, not from 3D annotations and a splat:

  box        the fruit's true box (centre, size, rotation whose first column is its axis),
             in the camera frame with its canonical roll (`geometry.canonical_boxes`);
  occlusion  1 - visible / pixels of the fruit alone (`synthetic_capture.fruit_visibility`),
             occluders being its own tree's leaves, wood and fruit;
  bbox2d     the box of the fruit-alone pixels (the whole fruit, occluded parts included);
  calyx      the true calyx point projected; visible by the pipeline's own test
             (`labels.calyx_pixels`: in front of `near_m`, inside the image, and the render's
             depth at its pixel no more than `depth_tolerance_m` in front of it).

FreshNet trained on these views shows what the network learns from perfect data; the same
network on the pipeline's rendered dataset, what the splat and the annotations cost.

    python -m experiments.truth_views --config=configs/build_dataset.py --workdir=DIR \
        --config.orchard=ORCHARD_DIR
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from freshnet_jax import geometry
from gsplat_jax.progress import ProgressBar
from orchard import annotations as ann
from orchard import build, labels, synthetic
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard.dataset import DatasetWriter, Labels


def truth_labels(renderer: sr.Renderer, render: sr.Render, camera, slots, config) -> Labels:
    """Labels of the fruit slots `slots` seen in `render` (see the module docstring).

    Args:
      renderer: the world's renderer; render: its render through `camera`.
      camera: anything with K [3, 3], cam_from_world [4, 4], width, height.
      slots: fruit slots to label (e.g. one tree's annotated fruits); a slot no pixel centre of
        the image sees alone gets no label.
      config: near_m and depth_tolerance_m of the calyx test (`occlusion.default_config()`,
        the build's config.labels), as `labels.calyx_pixels` applies them to the splat's labels.

    Returns:
      `orchard.dataset.Labels`, fruit_id = slot, in the order of `slots`.
    """
    seen = [(int(s), capture.fruit_visibility(renderer, render, int(s), camera)) for s in slots]
    seen = [(s, vis) for s, vis in seen if vis is not None]
    if not seen:
        return Labels.empty()
    idx = np.asarray([s for s, _ in seen], np.int64)
    fr = renderer.world.fruits
    pose = np.asarray(camera.cam_from_world, np.float64)
    world = geometry.Boxes(fr.center[idx], fr.size[idx], fr.rotation[idx])
    boxes = geometry.canonical_boxes(geometry.transform_boxes(world, pose))
    pitch, yaw = geometry.pitch_yaw_from_axis(boxes.axes)
    depth = np.where(render.depth > 0, render.depth, np.inf)  # 0: the ray hits nothing
    K = np.asarray(camera.K, np.float64)
    calyx_uv, calyx_visible = labels.calyx_pixels(fr.calyx[idx], pose, K, camera, depth, config)
    return Labels(
        fruit_id=idx,
        tree=np.asarray(fr.tree[idx], np.int64),
        bbox2d=np.asarray([vis["bbox"] for _, vis in seen], np.float64),
        center=boxes.centers,
        size=boxes.sizes,
        rotation=boxes.rotations,
        axis=boxes.axes,
        pitch=np.asarray(pitch),
        yaw=np.asarray(yaw),
        calyx_uv=calyx_uv,
        calyx_visible=calyx_visible,
        occlusion=np.asarray([vis["occlusion"] for _, vis in seen], np.float64),
        fruit_px=np.asarray([vis["pixels"] for _, vis in seen], np.int64),
        truncation=geometry.box_truncation(
            boxes.centers, boxes.sizes, boxes.rotations, K, camera.width, camera.height
        ),
    )


def build_truth_views(config, out) -> dict:
    """Writes the truth-labelled exact orbit views of `config.orchard` (a synthetic orchard
    folder) into the dataset folder `out`, with `config.orbit` (the build's orbit grid, by
    `build.orbit_jobs`) and `config.labels` (the calyx test). Returns a summary (views,
    labels, seconds)."""
    scene_dir = pathlib.Path(config.orchard)
    world, render_config = synthetic.load_world(scene_dir)
    renderer = sr.Renderer(world, render_config)
    trees = ann.read_trees(scene_dir / "trees.json")
    fr = world.fruits
    slots = {int(t.id): np.nonzero((fr.tree == t.id) & np.asarray(fr.annotated, bool))[0]
             for t in trees}  # fmt: skip
    jobs = build.orbit_jobs(trees, config.orbit)
    t0, count = time.perf_counter(), 0
    bar = ProgressBar(len(jobs))
    with DatasetWriter(out, "truth", "rendered", config.to_dict(),
                       build.trees_by_split(trees)) as writer:  # fmt: skip
        for j, (t, k, sample_id, pose, K, width, height) in enumerate(jobs):
            tid = int(t.id)
            camera = capture.Photo(sample_id, K, pose, width, height)
            render = renderer.render(K, pose, width, height, tree=tid)
            rgb = np.where((render.face >= 0)[..., None], render.rgb, 0).astype(np.uint8)
            lab = truth_labels(renderer, render, camera, slots[tid], config.labels)
            count += len(lab)
            writer.add(
                sample_id, t.split, tid, "rendered", rgb, render.depth, K, pose, lab,
                origin=f"tree {tid} view {k} (exact)",
            )  # fmt: skip
            bar.update(j + 1, stage="truth views")
    bar.close()
    return dict(views=len(jobs), labels=count, seconds=time.perf_counter() - t0)
