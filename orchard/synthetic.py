"""Procedural synthetic orchard with exact ground truth: the project's built-in data set.

`make_orchard(config, workdir)` builds the world of configs/orchard.py (synthetic_world: trees,
leaves, apples, ground, posts and wires, backdrop rows), photographs it along the paper-like
trajectory (synthetic_capture) with the exact ray caster (synthetic_render) and writes:

  WORKDIR/
    orchard.json        config, config_hash, counts (written last: marks a finished build)
    timings.json        seconds per stage (the only file that differs between identical runs)
    images/NAME.png     RGB photos
    depth/NAME.png      uint16 z-depth in mm, 0 = sky           (config.output.write_depth)
    instances/NAME.png  uint16 annotated fruit id + 1, 0 = none (config.output.write_instances)
    sparse/0/           COLMAP model: true poses, PINHOLE camera, surface points with tracks
    annotations.json    per fruit: id, tree, center, axis, calyx, size, rotation, mesh, ...
    meshes/fruit_ID.ply the fruit's surface (body and sepals), vertex colours, world frame
    trees.json          per tree: oriented box holding its fruits, split (train/val/test)
    visibility.jsonl    one line per fruit per photo it covers: image, fruit_id, pixels,
                        visible_pixels, occlusion, bbox (fruit alone, end exclusive)
    montage_rgb.png, montage_instances.png
    sfm/                optional real SfM and its report (config.run_sfm)

Rerunning with the same config (hash of everything but the SfM settings) reuses the build; a
changed config rebuilds it. The build is written to a temporary sibling folder and renamed into
place, so an interrupted run leaves nothing that looks finished.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
import shutil
import time

import cv2
import ml_collections
import numpy as np

from gsplat_jax.io import atomic
from orchard import annotations as ann
from orchard import synthetic_capture as capture
from orchard import synthetic_render as sr
from orchard import synthetic_shading as shading
from orchard import synthetic_world as sw
from orchard.synthetic_capture import Photo, trajectory  # noqa: F401  (public API)
from orchard.synthetic_render import Render, Renderer  # noqa: F401  (public API)
from orchard.synthetic_world import World, build_world  # noqa: F401  (public API)

# Bump when a code change alters what a given config produces (invalidates cached builds).
GENERATOR_VERSION = 1
MARKER = "orchard.json"
_NOT_HASHED = ("run_sfm", "sfm", "variant")


def config_hash(config) -> str:
    """Hash of the config fields that decide the build (not the SfM settings or the label)."""
    d = {k: v for k, v in config.to_dict().items() if k not in _NOT_HASHED}
    text = json.dumps(dict(config=d, version=GENERATOR_VERSION), sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def is_built(workdir, config) -> bool:
    """True when workdir holds a finished build of this config."""
    marker = pathlib.Path(workdir) / MARKER
    if not marker.exists():
        return False
    try:
        return json.loads(marker.read_text()).get("config_hash") == config_hash(config)
    except (json.JSONDecodeError, OSError):
        return False


def load_world(orchard_dir) -> tuple[sw.World, ml_collections.ConfigDict]:
    """The world of a built orchard and its render config, rebuilt from its orchard.json (the
    world is procedural: its config decides it). ValueError naming the folder if it holds no
    finished build."""
    marker = pathlib.Path(orchard_dir) / MARKER
    if not marker.exists():
        raise ValueError(f"{orchard_dir}: no {MARKER} (not a synthetic orchard, or unfinished)")
    config = ml_collections.ConfigDict(json.loads(marker.read_text())["config"])
    return sw.build_world(config), config.render


def make_orchard(config, workdir) -> dict:
    """Builds (or reuses) the orchard of `config` in `workdir`; returns the orchard.json dict."""
    workdir = pathlib.Path(workdir).absolute()
    if is_built(workdir, config):
        logging.info("orchard: reusing the build in %s (config %s)", workdir, config_hash(config))
    else:
        if workdir.exists() and any(workdir.iterdir()) and not (workdir / MARKER).exists():
            raise FileExistsError(
                f"{workdir} is not empty and holds no {MARKER}: refusing to replace it"
            )
        _clean_stale(workdir)
        tmp = workdir.parent / f".{workdir.name}.tmp-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        try:
            _build(config, tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        atomic.replace_folder(tmp, workdir)
        logging.info("orchard: wrote %s", workdir)
    info = json.loads((workdir / MARKER).read_text())
    if config.run_sfm:
        from orchard import synthetic_sfm

        info["sfm"] = synthetic_sfm.ensure_sfm(workdir, config)
    return info


def _clean_stale(workdir: pathlib.Path) -> None:
    """Removes temporary folders of earlier, interrupted runs (whose process is gone)."""
    if not workdir.parent.exists():
        return
    for p in workdir.parent.glob(f".{workdir.name}.*-*"):
        kind, _, pid = p.name.rpartition("-")
        if not kind.endswith((".tmp", ".old")) or not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
            if int(pid) != os.getpid():
                continue  # another live run owns it
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(p, ignore_errors=True)


def _build(config, out: pathlib.Path) -> None:
    timings = {}
    t0 = time.perf_counter()
    world = sw.build_world(config)
    timings["world_s"] = time.perf_counter() - t0
    logging.info(
        "orchard: world of %d trees, %d fruits, %d faces in %.1f s",
        len(world.row_x), world.num_fruits, len(world.faces), timings["world_s"],
    )  # fmt: skip
    t0 = time.perf_counter()
    renderer = sr.Renderer(world, config.render)
    renderer.trace(np.zeros((1, 3)), np.ones((1, 3)))  # builds the BVH
    timings["scene_s"] = time.perf_counter() - t0

    photos = capture.trajectory(config.capture, world.row_x, int(config.seed))
    oc = config.output
    for sub in ["images"] + ["depth"] * oc.write_depth + ["instances"] * oc.write_instances:
        (out / sub).mkdir()
    rng = np.random.default_rng([int(config.seed), 10])
    show = set(np.linspace(0, len(photos) - 1, min(oc.montage_photos, len(photos))).astype(int))
    thumbs, inst_thumbs, vis_lines, pts, cols, nrm = [], [], [], [], [], []
    t0 = time.perf_counter()
    render_s = 0.0
    for k, ph in enumerate(photos):
        t1 = time.perf_counter()
        r = renderer.render(ph.K, ph.cam_from_world, ph.width, ph.height)
        render_s += time.perf_counter() - t1
        _write_png(out / "images" / ph.name, cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR))
        if oc.write_depth:
            mm = np.clip(np.round(r.depth * 1000.0), 0, 65535).astype(np.uint16)
            _write_png(out / "depth" / ph.name, mm)
        if oc.write_instances:
            _write_png(out / "instances" / ph.name, (r.fruit + 1).astype(np.uint16))
        vis_lines += capture.visibility(renderer, r, ph)
        p, c, n = capture.sample_points(
            rng, renderer, r, ph, int(config.colmap.points_per_image), config.colmap.max_depth_m
        )
        pts.append(p)
        cols.append(c)
        nrm.append(n)
        if k in show:
            thumbs.append(r.rgb)
            inst_thumbs.append(capture.instance_colors(r))
        if (k + 1) % 10 == 0 or k + 1 == len(photos):
            logging.info("orchard: photo %d/%d", k + 1, len(photos))
    timings["photos_s"] = time.perf_counter() - t0
    timings["render_s"] = render_s
    timings["s_per_photo"] = timings["photos_s"] / max(len(photos), 1)

    t0 = time.perf_counter()
    points, colors, normals = np.concatenate(pts), np.concatenate(cols), np.concatenate(nrm)
    obs = capture.observations(renderer, points, normals, photos, config.colmap.depth_tolerance_m)
    counts = capture.write_colmap(
        out / "sparse" / "0", photos, points, colors, obs, int(config.colmap.min_track_length)
    )
    timings["colmap_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _write_truth(world, out)
    with open(out / "visibility.jsonl", "w") as fh:
        for line in vis_lines:
            fh.write(json.dumps(line) + "\n")
    cols_ = int(oc.montage_columns)
    _write_png(
        out / "montage_rgb.png",
        cv2.cvtColor(capture.montage(thumbs, cols_, oc.thumb_width), cv2.COLOR_RGB2BGR),
    )
    _write_png(
        out / "montage_instances.png",
        cv2.cvtColor(capture.montage(inst_thumbs, cols_, oc.thumb_width), cv2.COLOR_RGB2BGR),
    )
    timings["truth_s"] = time.perf_counter() - t0

    occ = np.array([v["occlusion"] for v in vis_lines])
    info = dict(
        config_hash=config_hash(config),
        generator_version=GENERATOR_VERSION,
        seed=int(config.seed),
        variant=config.variant,
        config=config.to_dict(),
        counts=dict(
            trees=len(world.row_x),
            fruits=world.num_fruits,
            faces=int(len(world.faces)),
            photos=len(photos),
            visibility_lines=len(vis_lines),
            mean_occlusion=float(occ.mean()) if len(occ) else None,
            **counts,
        ),
        splits={s: [i for i, x in enumerate(world.trees.split) if x == s] for s in ann.SPLITS},
    )
    (out / "timings.json").write_text(
        json.dumps({k: round(v, 3) for k, v in timings.items()}, indent=1) + "\n"
    )
    (out / MARKER).write_text(json.dumps(info, indent=1, default=list) + "\n")
    logging.info("orchard: timings %s", json.dumps({k: round(v, 2) for k, v in timings.items()}))


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


def _write_truth(world: sw.World, out: pathlib.Path) -> None:
    """annotations.json, meshes/fruit_ID.ply and trees.json."""
    import trimesh

    (out / "meshes").mkdir()
    fr = world.fruits
    fruits = []
    for i in range(world.num_fruits):
        v, f, used = world.fruit_mesh(i)
        slot = np.full(len(v), i)
        rgb = shading.fruit_albedo(fr, slot, v, np.zeros(len(v), np.float32))
        vcol = np.concatenate([np.round(rgb * 255), np.full((len(v), 1), 255)], 1).astype(np.uint8)
        # Sepal vertices keep their own dark colour.
        start, end = fr.face_start[i], fr.face_end[i]
        sep = world.faces[start:end][world.face_material[start:end] == sw.SEPAL]
        is_sep = np.isin(used, sep.ravel())
        vcol[is_sep, :3] = np.round(world.colors[used[is_sep]] * 255).astype(np.uint8)
        mesh = trimesh.Trimesh(v, f, vertex_colors=vcol, process=False)
        rel = f"meshes/fruit_{i:04d}.ply"
        (out / rel).write_bytes(mesh.export(file_type="ply"))
        fruits.append(
            ann.FruitAnnotation(
                id=i,
                tree=int(fr.tree[i]),
                center=fr.center[i],
                axis=fr.axis[i],
                calyx=fr.calyx[i],
                size=fr.size[i],
                rotation=fr.rotation[i],
                mesh=rel,
                extra=dict(
                    diameter=round(float(fr.size[i, 1:].max()), 6),
                    variety=fr.variety[i],
                    inside=round(float(fr.inside[i]), 4),
                ),
            )
        )
    ann.write_annotations(out / "annotations.json", fruits)
    tr = world.trees
    ann.write_trees(
        out / "trees.json",
        [
            ann.TreeBox(i, tr.box_center[i], tr.box_size[i], tr.box_rotation[i], tr.split[i])
            for i in range(len(tr.split))
        ],
    )
