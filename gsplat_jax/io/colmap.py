"""COLMAP models (text or binary, read with pycolmap) -> `SceneData`.

Layout: `DATA/images/...` and the model in `DATA/sparse/0/` (or `DATA/sparse/`, as
`colmap image_undistorter` writes it) with cameras, images and points3D as .bin or .txt.
COLMAP already uses our conventions (OpenCV frame, cam_from_world, pixel centres at +0.5), so poses
and intrinsics are taken unchanged.

PINHOLE and SIMPLE_PINHOLE cameras are used as they are (as are SIMPLE_RADIAL, RADIAL, OPENCV and
FULL_OPENCV whose distortion parameters are all exactly zero). Other cameras are refused with a
message that says how to undistort, or, with `undistort=True`, undistorted once with
`pycolmap.undistort_images` into a cache folder (never beside the data) that later calls reuse.

Every check runs before any training can start: the data folder, the model files, an empty model
(no cameras, no registered images), each image the model names (present, a readable image format,
header size equal to its camera's for PNG/JPEG), and files in the image folder that the model
does not know (an error unless `allow_unregistered=True`).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
import warnings

import numpy as np
import pycolmap

from gsplat_jax.camera import intrinsics
from gsplat_jax.io import atomic
from gsplat_jax.io.scene import (
    SceneData,
    SceneError,
    check_downscale,
    check_image_file,
    describe_unregistered,
    list_paths,
    make_scene,
    split_indices,
    unregistered_files,
)

__all__ = ["SceneError", "load_colmap", "model_dir_of"]

_PINHOLE = {"PINHOLE", "SIMPLE_PINHOLE"}
_PERSPECTIVE_WITH_DISTORTION = {"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
_MODEL_FILES = ("cameras", "images", "points3D")
_MARKER = ".complete"


def _model_format(folder: str) -> str | None:
    """'bin' or 'txt' if `folder` holds a whole COLMAP model in that format, else None."""
    for ext in ("bin", "txt"):
        if all(os.path.isfile(os.path.join(folder, f"{n}.{ext}")) for n in _MODEL_FILES):
            return ext
    return None


def model_dir_of(data_dir, sparse_dir: str | None = None) -> str:
    """The folder of the COLMAP model of `data_dir`: `sparse_dir` if given, else `sparse/0`,
    else `sparse`. Raises SceneError naming what is missing."""
    data_dir = os.fspath(data_dir)
    candidates = [sparse_dir] if sparse_dir is not None else [os.path.join("sparse", "0"), "sparse"]
    for rel in candidates:
        folder = os.path.join(data_dir, rel)
        if _model_format(folder):
            return folder
    folder = os.path.join(data_dir, candidates[0])
    if not os.path.isdir(folder):
        raise SceneError(f"{folder}: no COLMAP model folder (expected cameras, images, points3D)")
    present = sorted(os.listdir(folder))
    raise SceneError(
        f"{folder}: incomplete COLMAP model: need cameras, images and points3D as .bin or .txt, "
        f"found {present or 'nothing'}"
    )


def _is_pinhole(camera) -> bool:
    name = camera.model.name
    if name in _PINHOLE:
        return True
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    return name in _PERSPECTIVE_WITH_DISTORTION and not np.any(extra)


def _cam_from_world(image) -> np.ndarray:
    """[4, 4] float64 pose of a pycolmap Image (a method in pycolmap >= 3.12, a property before)."""
    pose = image.cam_from_world
    pose = pose() if callable(pose) else pose
    return np.concatenate([np.asarray(pose.matrix(), np.float64), [[0.0, 0.0, 0.0, 1.0]]])


def _undistorted_copy(model_dir: str, image_dir: str, image_paths: list[str], cache_dir) -> str:
    """Folder with `images/` and `sparse/` undistorted by pycolmap, made once per input: the key
    hashes the folders' paths and the size and mtime of every model file and image."""
    key = hashlib.sha1()
    key.update(os.path.abspath(model_dir).encode() + b"\0" + os.path.abspath(image_dir).encode())
    model_files = [os.path.join(model_dir, n) for n in sorted(os.listdir(model_dir))]
    for path in model_files + sorted(image_paths):
        stat = os.stat(path)
        key.update(f"{path}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    root = cache_dir or os.path.join(os.path.expanduser("~"), ".cache", "gsplat_jax")
    out = os.path.join(os.fspath(root), "undistorted", key.hexdigest()[:16])
    if os.path.isfile(os.path.join(out, _MARKER)):
        return out
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = f"{out}.{uuid.uuid4().hex}.tmp"
    try:
        pycolmap.undistort_images(tmp, model_dir, image_dir)
        if not _model_format(os.path.join(tmp, "sparse")):
            raise SceneError(f"{model_dir}: pycolmap.undistort_images wrote no model into {tmp}")
        open(os.path.join(tmp, _MARKER), "w").close()
        try:
            os.rename(tmp, out)  # fails if `out` exists (not empty)
        except OSError:
            # Another process may have finished the same copy meanwhile: keep its folder (it
            # may be reading it). Otherwise `out` is an incomplete earlier attempt.
            if not os.path.isfile(os.path.join(out, _MARKER)):
                atomic.replace_folder(tmp, out)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)
    return out


def _distortion_message(model_dir: str, image_dir: str, camera) -> str:
    return (
        f"{model_dir}: camera {camera.camera_id} is {camera.model.name} with distortion "
        f"{list(np.asarray(camera.params)[list(camera.extra_params_idxs())])}; only PINHOLE and "
        "SIMPLE_PINHOLE cameras are rendered. Undistort the model first, e.g.\n"
        f"  colmap image_undistorter --image_path {image_dir} --input_path {model_dir} "
        "--output_path OUT --output_type COLMAP\n"
        f"or in Python: pycolmap.undistort_images('OUT', '{model_dir}', '{image_dir}'), then load "
        "OUT (it holds images/ and sparse/); or pass undistort=True to have this loader do it "
        "into a cache folder."
    )


def load_colmap(
    data_dir,
    downscale: int = 1,
    test_every: int = 8,
    images_dir: str = "images",
    *,
    sparse_dir: str | None = None,
    allow_unregistered: bool = False,
    undistort: bool = False,
    cache_dir=None,
) -> SceneData:
    """Reads a COLMAP scene and checks it thoroughly (see the module docstring).

    Args:
      data_dir: folder with `images_dir` and the model (`sparse/0`, or `sparse`).
      downscale: integer factor >= 1 (sizes become full // downscale).
      test_every: every test_every-th image in sorted-name order is held out; 0 = none.
      images_dir: image folder relative to data_dir (image names are relative to it).
      sparse_dir: model folder relative to data_dir, instead of looking for sparse/0, sparse.
      allow_unregistered: ignore (with a warning) files in the image folder that the model does
        not know, instead of raising.
      undistort: undistort models with distorted cameras via pycolmap into `cache_dir`
        (default ~/.cache/gsplat_jax), reused by later calls on the same model.
      cache_dir: root of the undistortion cache.

    Returns:
      SceneData with the registered images in sorted-name order.

    Raises:
      SceneError: any of the problems listed in the module docstring, naming the path.
    """
    data_dir = os.fspath(data_dir)
    downscale = check_downscale(downscale)
    split_indices(0, test_every)  # validates test_every before any file work
    if not os.path.isdir(data_dir):
        raise SceneError(f"{data_dir}: data folder does not exist")
    model_dir = model_dir_of(data_dir, sparse_dir)
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with C++ messages
        raise SceneError(f"{model_dir}: cannot read the COLMAP model ({e})") from e
    if rec.num_cameras() == 0:
        raise SceneError(f"{model_dir}: empty COLMAP model (no cameras)")
    registered = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not registered:
        raise SceneError(f"{model_dir}: empty COLMAP model (no registered images)")
    image_dir = os.path.join(data_dir, images_dir)
    if not os.path.isdir(image_dir):
        raise SceneError(f"{image_dir}: image folder does not exist (model is {model_dir})")

    paths = [os.path.join(image_dir, im.name) for im in registered]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise SceneError(
            f"{image_dir}: {len(missing)} of {len(paths)} images named by the model "
            f"{model_dir} are missing: {list_paths(missing)}"
        )
    cams = [rec.cameras[im.camera_id] for im in registered]
    for path, cam in zip(paths, cams, strict=True):
        check_image_file(path, (cam.width, cam.height))
    extra = unregistered_files(image_dir, {im.name for im in rec.images.values()})
    if extra:
        clause = f"that the model {model_dir} does not know"
        message = describe_unregistered(image_dir, extra, clause)
        if not allow_unregistered:
            raise SceneError(message)
        warnings.warn(message, stacklevel=2)

    distorted = [c for c in {c.camera_id: c for c in cams}.values() if not _is_pinhole(c)]
    if distorted:
        if not undistort:
            raise SceneError(_distortion_message(model_dir, image_dir, distorted[0]))
        out = _undistorted_copy(model_dir, image_dir, paths, cache_dir)
        return load_colmap(out, downscale, test_every, "images", sparse_dir="sparse")

    Ks = [
        intrinsics(c.focal_length_x, c.focal_length_y, c.principal_point_x, c.principal_point_y)
        for c in cams
    ]
    point_ids = sorted(rec.points3D)
    points = np.array([rec.points3D[i].xyz for i in point_ids], np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[i].color for i in point_ids], np.uint8).reshape(-1, 3)
    return make_scene(
        names=[im.name for im in registered],
        image_paths=paths,
        Ks_full=np.stack(Ks),
        cam_from_world=np.stack([_cam_from_world(im) for im in registered]),
        full_sizes=[(c.width, c.height) for c in cams],
        points=points,
        colors=colors,
        downscale=downscale,
        test_every=test_every,
        source=model_dir,
    )
