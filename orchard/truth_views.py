"""The orbit views of a synthetic orchard rendered exactly and labelled from its truth.

`build_truth_views` writes the dataset `build.build_rendered` writes (the same orbit grid around
the same tree origins, the same sample ids, splits by tree), but each view is the exact ray-cast
render of its tree alone (`synthetic_render.Renderer.render(..., tree=t)`: the ground, posts and
other trees are transparent, as outside a tree's own splat; black, no depth where a ray hits
nothing) and its labels come from the world's truth, not from 3D annotations and a splat:

  box        the fruit's true box (centre, size, rotation whose first column is its axis),
             in the camera frame;
  occlusion  1 - visible / pixels of the fruit alone (`synthetic_capture.fruit_visibility`),
             occluders being its own tree's leaves, wood and fruit;
  bbox2d     the box of the fruit-alone pixels (the whole fruit, occluded parts included);
  calyx      the true calyx point projected; visible where the render's depth at its pixel lies
             no more than `labels.depth_tolerance_m` in front of it.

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
from orchard import synthetic, views
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard.dataset import DatasetWriter, Labels


def truth_labels(renderer: sr.Renderer, render: sr.Render, camera, slots, tolerance: float):
    """Labels of the fruit slots `slots` seen in `render` (see the module docstring).

    Args:
      renderer: the world's renderer; render: its render through `camera`.
      camera: anything with K [3, 3], cam_from_world [4, 4], width, height.
      slots: fruit slots to label (e.g. one tree's annotated fruits); a slot no pixel centre of
        the image sees alone gets no label.
      tolerance: metres, the calyx visibility test's.

    Returns:
      `orchard.dataset.Labels`, fruit_id = slot.
    """
    fr = renderer.world.fruits
    K = np.asarray(camera.K, np.float64)
    pose = np.asarray(camera.cam_from_world, np.float64)
    rows = []
    for slot in slots:
        vis = capture.fruit_visibility(renderer, render, int(slot), camera)
        if vis is None:
            continue
        box = geometry.transform_boxes(
            geometry.Boxes(fr.center[slot][None], fr.size[slot][None], fr.rotation[slot][None]),
            pose,
        )
        axis = box.rotations[0][:, 0]
        pitch, yaw = geometry.pitch_yaw_from_axis(axis[None])
        c = pose[:3, :3] @ fr.calyx[slot] + pose[:3, 3]
        z = c[2] if c[2] > 1e-6 else 1.0  # behind the camera: any finite pixel, not visible
        u, v = K[0, 0] * c[0] / z + K[0, 2], K[1, 1] * c[1] / z + K[1, 2]
        col, row = int(np.floor(u)), int(np.floor(v))
        visible = c[2] > 1e-6 and 0 <= col < camera.width and 0 <= row < camera.height
        if visible:
            seen = float(render.depth[row, col])  # 0: the ray hits nothing
            visible = seen == 0.0 or c[2] - seen <= tolerance
        rows.append(
            dict(
                fruit_id=int(slot),
                tree=int(fr.tree[slot]),
                bbox2d=vis["bbox"],
                center=box.centers[0],
                size=box.sizes[0],
                rotation=box.rotations[0],
                axis=axis,
                pitch=float(np.asarray(pitch)[0]),
                yaw=float(np.asarray(yaw)[0]),
                calyx_uv=[u, v],
                calyx_visible=bool(visible),
                occlusion=vis["occlusion"],
                fruit_px=vis["pixels"],
            )  # fmt: skip
        )
    return Labels.from_json(rows)


def build_truth_views(config, out) -> dict:
    """Writes the truth-labelled exact orbit views of `config.orchard` (a synthetic orchard
    folder) into the dataset folder `out`, with `config.orbit` (the build's orbit grid) and
    `config.labels.depth_tolerance_m`. Returns a summary (views, labels, seconds)."""
    scene_dir = pathlib.Path(config.orchard)
    world, render_config = synthetic.load_world(scene_dir)
    renderer = sr.Renderer(world, render_config)
    trees = ann.read_trees(scene_dir / "trees.json")
    splits: dict = {}
    for t in trees:
        splits.setdefault(t.split, []).append(int(t.id))
    fr = world.fruits
    jobs = []
    for t in trees:
        poses, K, width, height = views.orbit_cameras(t.center, config.orbit)
        jobs += [(t, k, pose, K, width, height) for k, pose in enumerate(poses)]
    t0, count = time.perf_counter(), 0
    bar = ProgressBar(len(jobs))
    with DatasetWriter(out, "truth", "rendered", config.to_dict(), splits) as writer:
        for j, (t, k, pose, K, width, height) in enumerate(jobs):
            tid = int(t.id)
            camera = capture.Photo(f"t{tid:02d}_v{k:05d}", K, pose, width, height)
            render = renderer.render(K, pose, width, height, tree=tid)
            rgb = np.where((render.face >= 0)[..., None], render.rgb, 0).astype(np.uint8)
            slots = np.nonzero((fr.tree == tid) & np.asarray(fr.annotated, bool))[0]
            lab = truth_labels(renderer, render, camera, slots, config.labels.depth_tolerance_m)
            count += len(lab)
            writer.add(
                camera.name, t.split, tid, "rendered", rgb, render.depth, K, pose, lab,
                origin=f"tree {tid} view {k} (exact)",
            )  # fmt: skip
            bar.update(j + 1, stage="truth views")
    bar.close()
    return dict(views=len(jobs), labels=count, seconds=time.perf_counter() - t0)
