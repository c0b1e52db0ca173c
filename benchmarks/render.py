"""Renderer speed and memory on the shared garden scene, and how they scale.

    python -m benchmarks.render [--out garden.png] [--repeats 5] [--no-scaling] [--tile-size N]

The garden scene (../shared/data/test_garden.npz): its 138,766 SfM points as Gaussians with a
fixed seed (scales uniform in [0, 0.02), random unit quaternions, opacities uniform in [0, 1),
the points' colours), camera 0 at 648x420. Prints forward and forward+backward times (median
of `--repeats` runs after compilation) and peak memory (XLA's buffer assignment for the
compiled step: arguments + outputs + temporaries; and the process's peak RSS), then a scaling
table over the number of Gaussians and the image size. Runs on whatever device JAX picks.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from gsplat_jax import rasterization
from gsplat_jax.camera import scale_intrinsics
from gsplat_jax.io import atomic
from gsplat_jax.rendering import fastest_tile_size

GARDEN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "test_garden.npz"


def garden_scene(num_gaussians: int | None = None, seed: int = 0):
    """Gaussians on the garden points (resampled with jitter to `num_gaussians` if given).

    Returns (means, quats, scales, opacities, colors) arrays and (viewmat, K, width, height).
    """
    data = np.load(GARDEN)
    rng = np.random.default_rng(seed)
    points = data["means3d"].astype(np.float32)
    rgb = data["colors"].astype(np.float32) / 255.0
    if num_gaussians is not None and num_gaussians != points.shape[0]:
        pick = rng.choice(points.shape[0], num_gaussians, replace=num_gaussians > points.shape[0])
        points = points[pick] + rng.normal(0.0, 0.005, (num_gaussians, 3)).astype(np.float32)
        rgb = rgb[pick]
    n = points.shape[0]
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    scales = rng.uniform(0.0, 0.02, (n, 3)).astype(np.float32)
    opacities = rng.uniform(0.0, 1.0, n).astype(np.float32)
    arrays = tuple(jnp.asarray(x) for x in (points, quats, scales, opacities, rgb))
    camera = (data["viewmats"][0], data["Ks"][0], int(data["width"]), int(data["height"]))
    return arrays, camera


def _time(fn, args, repeats: int) -> float:
    """Median wall time in ms of `fn(*args)` after one compiling call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def _peak_bytes(fn, args) -> int:
    """Arguments + outputs + temporaries of the compiled function (XLA buffer assignment)."""
    stats = fn.lower(*args).compile().memory_analysis()
    if stats is None:
        return 0
    return (
        stats.argument_size_in_bytes
        + stats.output_size_in_bytes
        + stats.temp_size_in_bytes
        - stats.alias_size_in_bytes
    )


def measure(arrays, viewmat, K, width, height, repeats: int, tile_size: int = 16):
    """Forward ms, forward+backward ms, compiled peak bytes, intersections, first image."""
    viewmat, K = jnp.asarray(viewmat), jnp.asarray(K)
    kwargs = dict(width=width, height=height, tile_size=tile_size)
    image, _, info = rasterization(*arrays, viewmat, K, **kwargs)
    kwargs["capacity"] = info["capacity"]

    def forward(*a):
        return rasterization(*a, viewmat, K, **kwargs)[0]

    def loss(*a):
        return jnp.sum(rasterization(*a, viewmat, K, **kwargs)[0])

    fwd = jax.jit(forward)
    fwd_bwd = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3, 4)))
    return dict(
        forward_ms=_time(fwd, arrays, repeats),
        forward_backward_ms=_time(fwd_bwd, arrays, repeats),
        peak_bytes=_peak_bytes(fwd_bwd, arrays),
        intersections=int(info["num_intersections"]),
        image=np.asarray(image),
    )


def _resized_camera(K, width, height, new_width, new_height):
    """Intrinsics of the garden camera resampled to a new size (aspect changes crop/pad)."""
    factor = new_width / width
    K2 = scale_intrinsics(np.asarray(K, np.float32), factor)
    K2[1, 2] += 0.5 * (new_height - height * factor)
    return K2


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the garden render to this PNG")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-scaling", action="store_true", help="skip the scaling table")
    parser.add_argument(
        "--tile-size", type=int, default=None,
        help="tile edge in pixels (default: 8 on CPU, where smaller tiles walk shorter lists; "
        "16, gsplat's and the API's default, elsewhere)",
    )  # fmt: skip
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats}: must be at least 1")
    if args.tile_size is None:
        args.tile_size = fastest_tile_size()
    if not GARDEN.exists():
        raise SystemExit(f"error: {GARDEN} not found (the shared data folder beside the repo)")

    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}"
    )
    arrays, (viewmat, K, width, height) = garden_scene()
    r = measure(arrays, viewmat, K, width, height, args.repeats, args.tile_size)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    print(f"garden: {arrays[0].shape[0]} Gaussians, {width}x{height}, tile {args.tile_size}, "
          f"binning buffer {r['intersections']}")  # fmt: skip
    print(f"  forward           {r['forward_ms']:8.1f} ms (median of {args.repeats})")
    print(f"  forward+backward  {r['forward_backward_ms']:8.1f} ms")
    print(f"  peak memory       {r['peak_bytes'] / 2**30:8.2f} GiB compiled step, "
          f"{rss:.2f} GiB process RSS")  # fmt: skip
    if args.out is not None:
        bgr = (np.clip(r["image"], 0.0, 1.0)[..., ::-1] * 255.0 + 0.5).astype(np.uint8)
        with atomic.writing(args.out, suffix=args.out.suffix) as tmp:
            if not cv2.imwrite(str(tmp), bgr):
                raise SystemExit(f"{args.out}: could not write the image (folder? extension?)")
        print(f"  wrote {args.out}")
    if args.no_scaling:
        return

    print("\nscaling (forward / forward+backward ms, compiled peak GiB)")
    print(f"{'gaussians':>10} {'image':>10} {'buffer':>9} {'fwd':>8} {'fwd+bwd':>9} {'GiB':>6}")
    rows = [(n, (width, height)) for n in (10_000, 100_000, 1_000_000)]
    rows += [(None, size) for size in ((256, 256), (width, height), (1280, 720), (1920, 1080))]
    for n, (w, h) in rows:
        scene, _ = garden_scene(n) if n is not None else (arrays, None)
        K2 = _resized_camera(K, width, height, w, h)
        r = measure(scene, viewmat, K2, w, h, args.repeats, args.tile_size)
        print(f"{scene[0].shape[0]:>10} {f'{w}x{h}':>10} {r['intersections']:>9} "
              f"{r['forward_ms']:>8.1f} {r['forward_backward_ms']:>9.1f} "
              f"{r['peak_bytes'] / 2**30:>6.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
