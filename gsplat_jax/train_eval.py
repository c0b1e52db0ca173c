"""Held-out evaluation of a trained splat: PSNR, SSIM, renders beside photos, depth PNGs."""

from __future__ import annotations

import os
import pathlib

import cv2
import jax.numpy as jnp
import numpy as np

from gsplat_jax import losses
from gsplat_jax.gaussians import Gaussians
from gsplat_jax.io import SceneData, atomic, load_images
from gsplat_jax.rendering import rasterization


def depth_to_png16(depth: np.ndarray) -> np.ndarray:
    """Depth in metres [H, W] -> uint16 millimetres (0 = no depth, clipped at 65.535 m)."""
    mm = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0) * 1000.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def _write_png(path: str, image: np.ndarray) -> None:
    """Writes an RGB uint8 (or uint16 single-channel) PNG atomically."""
    out = image[..., ::-1] if image.ndim == 3 else image
    with atomic.writing(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(out)):
            raise OSError(f"could not write {path}")


def render_view(gaussians: Gaussians, K, cam_from_world, width: int, height: int, config):
    """RGB [H, W, 3] in [0, 1] and expected depth [H, W] (metres) of one view."""
    out, alpha, _ = rasterization(
        gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, gaussians.sh,
        jnp.asarray(cam_from_world), jnp.asarray(K), width=width, height=height,
        sh_degree=gaussians.sh_degree, render_mode="RGB+ED",
        backgrounds=jnp.asarray(config.background, jnp.float32), tile_size=config.tile_size,
    )  # fmt: skip
    depth = jnp.where(alpha[..., 0] > 0.5, out[..., 3], 0.0)
    return np.asarray(jnp.clip(out[..., :3], 0.0, 1.0)), np.asarray(depth)


def output_stem(name: str) -> str:
    """The file stem of an image's outputs: its name relative to the image folder without the
    extension, folders joined by '__' (so that cam0/0001.jpg and cam1/0001.jpg stay apart)."""
    return "__".join(pathlib.PurePath(os.path.splitext(name)[0]).parts)


def evaluate(gaussians: Gaussians, scene: SceneData, config, outdir: str, test_cams) -> dict:
    """Renders the held-out views, writes `outdir/renders/STEM.png` (render | photo) and
    `outdir/depth/STEM.png` (uint16 mm; `output_stem`), and returns mean psnr and ssim (None,
    JSON's null, when there are no held-out views: `test_every = 0`)."""
    os.makedirs(os.path.join(outdir, "renders"), exist_ok=True)
    os.makedirs(os.path.join(outdir, "depth"), exist_ok=True)
    indices = scene.test_indices
    photos = load_images(scene, indices) if len(indices) else []
    psnrs, ssims = [], []
    for j, (i, photo) in enumerate(zip(indices, photos, strict=True)):
        K, cam_from_world = test_cams[0][j], test_cams[1][j]
        rgb, depth = render_view(gaussians, K, cam_from_world, photo.shape[1], photo.shape[0],
                                 config)  # fmt: skip
        target = photo.astype(np.float32) / 255.0
        psnrs.append(float(losses.psnr(jnp.asarray(rgb), jnp.asarray(target))))
        ssims.append(float(losses.ssim(jnp.asarray(rgb), jnp.asarray(target))))
        stem = output_stem(scene.names[i])
        side = np.concatenate([(rgb * 255.0 + 0.5).astype(np.uint8), photo], axis=1)
        _write_png(os.path.join(outdir, "renders", f"{stem}.png"), side)
        _write_png(os.path.join(outdir, "depth", f"{stem}.png"), depth_to_png16(depth))
    views = zip(indices, psnrs, ssims, strict=True)
    return dict(
        psnr=float(np.mean(psnrs)) if psnrs else None,
        ssim=float(np.mean(ssims)) if ssims else None,
        per_view={scene.names[i]: dict(psnr=p, ssim=s) for i, p, s in views},
    )
