"""Posed photos in memory: the scene that the COLMAP and nerfstudio importers both produce.

`SceneData` holds host-side numpy arrays in our conventions (OpenCV camera frame,
`cam_from_world` 4x4, K 3x3 with pixel centres at +0.5), one entry per registered image in sorted
name order, already adjusted to the integer downscale factor `f`:

  width = full_width // f, height = full_height // f (floor). `load_images` first drops the last
  `full_width % f` columns and `full_height % f` rows (right and bottom edge, so the principal
  point is unchanged), then averages exact f x f blocks (cv2.INTER_AREA). Downscaled pixel i
  covers full-resolution pixels [i f, (i + 1) f), so a point at continuous pixel (u, v) lands at
  (u / f, v / f) and K = scale_intrinsics(K_full, 1 / f) is exact, pixel centres included.

The held-out test views are every `test_every`-th image in sorted-name order (index % test_every
== 0), as the 3DGS papers do with llffhold = 8; `test_every = 0` keeps every image for training.

Image files are checked cheaply when a scene is built (exists; PNG/JPEG size read from the header
and compared with the camera; other formats must have a signature cv2 recognises); they are fully
decoded only by `load_images`, which raises `SceneError` for files that fail to decode.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import struct

import cv2
import jax.numpy as jnp
import numpy as np

from gsplat_jax.camera import Camera, camera_center, scale_intrinsics

# EXIF orientation is ignored, as COLMAP and nerfstudio do: poses refer to the stored pixel grid.
_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
_JPEG_SOF = {0xC0 + i for i in range(16)} - {0xC4, 0xC8, 0xCC}  # start-of-frame markers


class SceneError(ValueError):
    """Input that cannot become a scene; the message names the offending path and the problem."""


@dataclasses.dataclass(frozen=True)
class SceneData:
    """Registered images, their cameras and the SfM points of one scene (numpy, host side).

    Attributes:
      names: [N] image names (relative paths as the model spells them), sorted.
      image_paths: [N] paths of the image files on disk.
      Ks: [N, 3, 3] float32 intrinsics after downscaling.
      cam_from_world: [N, 4, 4] float32 world -> camera (OpenCV frame).
      widths, heights: [N] int image sizes after downscaling (full // downscale).
      full_sizes: [N, 2] int (width, height) of the image files at full resolution.
      points: [P, 3] float32 SfM points in world coordinates (P may be 0).
      colors: [P, 3] uint8 RGB colours of the points.
      train_indices, test_indices: int index arrays into the N images (disjoint, sorted).
      downscale: the integer downscale factor applied.
      source: the model folder or transforms file the scene was read from.
    """

    names: tuple[str, ...]
    image_paths: tuple[str, ...]
    Ks: np.ndarray
    cam_from_world: np.ndarray
    widths: np.ndarray
    heights: np.ndarray
    full_sizes: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    train_indices: np.ndarray
    test_indices: np.ndarray
    downscale: int
    source: str

    @property
    def num_images(self) -> int:
        return len(self.names)


def check_downscale(downscale) -> int:
    """The downscale factor as an int >= 1, or SceneError."""
    try:
        ok = not isinstance(downscale, bool) and float(downscale).is_integer() and downscale >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise SceneError(f"downscale must be an integer >= 1, got {downscale!r}")
    return int(downscale)


def split_indices(num_images: int, test_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) indices: test = every `test_every`-th image (i % test_every == 0).

    test_every = 0 puts every image in train; 1 would leave nothing to train on and is refused.
    """
    try:
        ok = not isinstance(test_every, bool) and int(test_every) == test_every >= 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise SceneError(f"test_every must be an integer >= 0, got {test_every!r}")
    if test_every == 1:
        raise SceneError("test_every = 1 holds out every image and leaves none to train on")
    index = np.arange(num_images)
    is_test = (index % test_every == 0) if test_every else np.zeros(num_images, bool)
    return index[~is_test], index[is_test]


def image_header_size(path: str) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header (a few hundred bytes read), else None."""
    with open(path, "rb") as f:
        head = f.read(32)
        if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR" and len(head) >= 24:
            return struct.unpack(">II", head[16:24])
        if not head.startswith(b"\xff\xd8"):
            return None
        f.seek(2)
        while True:
            byte = f.read(1)
            while byte == b"\xff":  # fill bytes before a marker
                byte = f.read(1)
            if not byte:
                return None
            marker = byte[0]
            if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
                continue
            raw = f.read(2)
            if len(raw) < 2:
                return None
            length = struct.unpack(">H", raw)[0]
            if length < 2:
                return None
            if marker in _JPEG_SOF:
                data = f.read(5)
                if len(data) < 5:
                    return None
                height, width = struct.unpack(">HH", data[1:5])
                return width, height
            f.seek(length - 2, os.SEEK_CUR)
            if f.read(1) != b"\xff":
                return None
            f.seek(-1, os.SEEK_CUR)


def check_image_file(path: str, expected_size: tuple[int, int] | None = None) -> None:
    """Cheap check that `path` is an image (and of `expected_size` (w, h) if the header says).

    Raises SceneError naming the file: missing, not an image cv2 can read, or of another size.
    """
    if not os.path.isfile(path):
        raise SceneError(f"{path}: image file is missing")
    size = image_header_size(path)
    if size is None and not cv2.haveImageReader(path):
        raise SceneError(f"{path}: not an image file (no image format cv2 can decode)")
    if size is not None and expected_size is not None and tuple(size) != tuple(expected_size):
        raise SceneError(
            f"{path}: image is {size[0]}x{size[1]} but its camera is "
            f"{expected_size[0]}x{expected_size[1]}; use the full-resolution images the model "
            "was made from (downscaling is the `downscale` argument's job)"
        )


def unregistered_files(folder: str, known: set[str]) -> list[str]:
    """Paths of files under `folder` (recursive, dot-files skipped) whose relative path with '/'
    separators is not in `known`, sorted."""
    extra = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in files:
            if name.startswith("."):
                continue
            path = os.path.join(root, name)
            rel = os.path.relpath(path, folder).replace(os.sep, "/")
            if rel not in known:
                extra.append(path)
    return sorted(extra)


def list_paths(paths: list[str], limit: int = 5) -> str:
    """'a, b, c and 4 more': the first `limit` paths of a list, for error messages."""
    more = f" and {len(paths) - limit} more" if len(paths) > limit else ""
    return ", ".join(paths[:limit]) + more


def describe_unregistered(folder: str, extra: list[str], clause: str) -> str:
    """The message for files in `folder` that the model does not know, e.g. clause = "that the
    model M does not know"."""
    non_images = [p for p in extra if image_header_size(p) is None and not cv2.haveImageReader(p)]
    shown = list_paths([os.path.relpath(p, folder) for p in extra])
    kind = f" ({len(non_images)} of them not image files)" if non_images else ""
    return (
        f"{folder}: {len(extra)} file(s) {clause}{kind}: {shown}; "
        "remove them or pass allow_unregistered=True to ignore them"
    )


def make_scene(
    *,
    names,
    image_paths,
    Ks_full,
    cam_from_world,
    full_sizes,
    points,
    colors,
    downscale: int,
    test_every: int,
    source: str,
) -> SceneData:
    """Sorts images by name, applies the downscale to sizes and K, and splits train/test.

    Args:
      names, image_paths: [N] per image, any order; names must be unique.
      Ks_full: [N, 3, 3] intrinsics of the full-resolution images.
      cam_from_world: [N, 4, 4] poses (OpenCV frame).
      full_sizes: [N, 2] (width, height) of the full-resolution images.
      points: [P, 3] SfM points; colors: [P, 3] uint8.
    """
    downscale = check_downscale(downscale)
    if len(set(names)) != len(names):
        raise SceneError(f"{source}: duplicate image names")
    order = sorted(range(len(names)), key=lambda i: names[i])
    full_sizes = np.asarray(full_sizes, np.int64).reshape(-1, 2)[order]
    widths, heights = full_sizes[:, 0] // downscale, full_sizes[:, 1] // downscale
    if len(order) and (widths.min() < 1 or heights.min() < 1):
        raise SceneError(f"{source}: downscale {downscale} leaves an image with no pixels")
    Ks = np.asarray(Ks_full, np.float64).reshape(-1, 3, 3)[order]
    poses = np.asarray(cam_from_world, np.float64).reshape(-1, 4, 4)[order]
    train, test = split_indices(len(order), test_every)
    return SceneData(
        names=tuple(names[i] for i in order),
        image_paths=tuple(os.fspath(image_paths[i]) for i in order),
        Ks=scale_intrinsics(Ks, 1.0 / downscale).astype(np.float32),
        cam_from_world=poses.astype(np.float32),
        widths=widths,
        heights=heights,
        full_sizes=full_sizes,
        points=np.asarray(points, np.float32).reshape(-1, 3),
        colors=np.asarray(colors, np.uint8).reshape(-1, 3),
        train_indices=train,
        test_indices=test,
        downscale=downscale,
        source=os.fspath(source),
    )


def _load_one(scene: SceneData, i: int) -> np.ndarray:
    path, f = scene.image_paths[i], scene.downscale
    image = cv2.imread(path, _IMREAD_FLAGS)
    if image is None:
        raise SceneError(f"{path}: cannot decode the image (corrupt or not an image)")
    full_w, full_h = (int(s) for s in scene.full_sizes[i])
    if image.shape[:2] != (full_h, full_w):
        raise SceneError(
            f"{path}: image is {image.shape[1]}x{image.shape[0]} but its camera is "
            f"{full_w}x{full_h}"
        )
    w, h = int(scene.widths[i]), int(scene.heights[i])
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if f > 1:
        image = cv2.resize(image[: h * f, : w * f], (w, h), interpolation=cv2.INTER_AREA)
    return image


def to_uint8(rgb) -> np.ndarray:
    """[..., 3] uint8 RGB of colours in [0, 1] (rounded, clipped), e.g. a render; uint8
    input (a photo as `load_images` gives it) is returned as it is."""
    if isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8:
        return rgb
    return np.clip(np.round(np.asarray(rgb, np.float32) * 255.0), 0, 255).astype(np.uint8)


def load_images(scene: SceneData, indices=None, num_threads: int = 4) -> list[np.ndarray]:
    """Decodes and downscales images. indices: default all -> list of uint8 RGB [H_i, W_i, 3].

    Alpha channels are dropped; grey images are expanded to RGB.
    """
    indices = range(scene.num_images) if indices is None else [int(i) for i in indices]
    with concurrent.futures.ThreadPoolExecutor(max(1, num_threads)) as pool:
        return list(pool.map(lambda i: _load_one(scene, i), indices))


def cameras(scene: SceneData, indices=None) -> list[Camera]:
    """Camera pytrees (jax arrays, float32) of the given images (default all)."""
    indices = range(scene.num_images) if indices is None else [int(i) for i in indices]
    return [
        Camera(
            K=jnp.asarray(scene.Ks[i]),
            cam_from_world=jnp.asarray(scene.cam_from_world[i]),
            width=int(scene.widths[i]),
            height=int(scene.heights[i]),
        )
        for i in indices
    ]


def scene_extent(scene: SceneData, indices=None) -> float:
    """1.1 x the largest distance of a camera centre from their mean (3DGS's getNerfppNorm).

    indices: the cameras to use; default the training cameras (as 3DGS), or all if there are
    none. Returns 1.0 for a degenerate rig (one camera, or all centres coincide).
    """
    if indices is None:
        indices = scene.train_indices if len(scene.train_indices) else np.arange(scene.num_images)
    centres = camera_center(np.asarray(scene.cam_from_world, np.float64)[np.asarray(indices)])
    if len(centres) == 0:
        return 1.0
    radius = float(np.linalg.norm(centres - centres.mean(axis=0), axis=-1).max()) * 1.1
    return radius if radius > 1e-8 else 1.0
