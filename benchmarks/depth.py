r"""Depth accuracy of a splat against the synthetic orchard's exact depth images.

  python -m benchmarks.depth --orchard=ORCHARD_DIR --splat=SPLAT_PLY [--every=8]

For every `--every`-th photo, renders the splat's expected depth ('ED'), median depth ('MD')
and surface depth ('SD') from the photo's camera and prints, per mode, the error (rendered -
exact, mm) on the pixels that the orchard's instance image marks as fruit (eroded by 2 px,
away from the silhouette edges) and on all pixels nearer than 10 m where both the splat
(alpha >= 0.5) and the exact depth see something: median, 10th and 90th percentiles, and the
share within 10 mm. These depths are what the dataset build writes as depth images
(`depth_mode`) and what the occlusion tests compare (`labels.depth_mode`).
"""

from __future__ import annotations

import argparse
import pathlib

import cv2
import numpy as np

from gsplat_jax import rendering
from gsplat_jax.io import colmap, ply
from gsplat_jax.io import scene as scene_io

MODES = ("ED", "MD", "SD")


def _read_png(path: pathlib.Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SystemExit(f"{path}: missing or unreadable (an orchard from experiments.make_orchard "
                         "with output.write_depth and write_instances)")  # fmt: skip
    return image


def _summary(errors_m: np.ndarray) -> str:
    if errors_m.size == 0:
        return "no pixel seen by both (n=0)"
    d = errors_m * 1e3
    p10, p50, p90 = np.percentile(d, [10, 50, 90])
    return (f"median {p50:+7.1f}  p10 {p10:+7.1f}  p90 {p90:+8.1f} mm, "
            f"within 10 mm {np.mean(np.abs(d) < 10):5.1%}  (n={d.size})")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--orchard", required=True)
    p.add_argument("--splat", required=True)
    p.add_argument("--every", type=int, default=8)
    args = p.parse_args()
    if args.every < 1:
        p.error(f"--every={args.every}: must be at least 1")
    orchard = pathlib.Path(args.orchard)
    scene = colmap.load_colmap(orchard, test_every=0)
    splat = ply.read_ply(args.splat)
    errors = {(m, where): [] for m in MODES for where in ("fruit", "all")}
    for i in range(0, scene.num_images, args.every):
        stem = pathlib.Path(scene.image_paths[i]).stem
        exact = _read_png(orchard / "depth" / f"{stem}.png") / 1000.0
        # A fruit's interior: its pixels whose 5 x 5 neighbourhood is all this fruit (not the
        # union's erosion, which kept the edges between touching fruits).
        inst = _read_png(orchard / "instances" / f"{stem}.png").astype(np.uint16)
        box = np.ones((5, 5), np.uint8)
        interior = (inst > 0) & (cv2.erode(inst, box) == inst) & (cv2.dilate(inst, box) == inst)
        (cam,) = scene_io.cameras(scene, [i])
        for mode in MODES:
            depth, alpha, _ = rendering.render(splat, cam, render_mode=mode)
            depth, alpha = np.asarray(depth[..., 0]), np.asarray(alpha[..., 0])
            seen = (alpha >= 0.5) & (exact > 0) & (exact < 10.0) & (depth > 0)
            errors[(mode, "fruit")].append((depth - exact)[seen & interior])
            errors[(mode, "all")].append((depth - exact)[seen])
    print(f"{args.splat} against {orchard}/depth, every {args.every}th photo")
    for (mode, where), e in errors.items():
        print(f"{mode} {where:5s}: {_summary(np.concatenate(e))}")


if __name__ == "__main__":
    main()
