"""Novel-view cameras (the paper's orbit grid around a tree) and image patching (section 2.3).

Orbit grid (paper section 2.3.2, table "Settings for rendering images around a tree"): for each
tree the camera is first raised to a height offset above the tree origin, then turned to a roll,
pitch and yaw, and finally moved backwards along its viewing direction to a distance. It so
aims at the point `tree_center + (0, 0, height)`, which projects to the principal point (the
image centre) whatever the roll. The paper's grid, `default_config()`:

  height    3 steps  -0.5 .. 0.7 m        (inclusive)
  roll      7 steps  -90 .. 90 degrees    (inclusive; rotation about the optical axis)
  pitch     3 steps  -45 .. 45 degrees    (inclusive; > 0 looks down, the DESIGN.md axis
                                           convention v = (cos p cos y, cos p sin y, -sin p))
  yaw      32 steps    0 .. 360 degrees   (360 excluded: it is yaw 0 again)
  distance  2 steps  2.7 .. 3.2 m         (inclusive)

-> 3 * 7 * 3 * 32 * 2 = 4,032 views a tree. The images use the intrinsics of the paper's patched
photos: 1300 x 1300 pixels, focal 24 mm on the Nikon Z6's 35.9 mm wide sensor at 6048 pixels
(fx = fy = 4043.2 px), principal point at the centre. `scale` shrinks image and focal together.

Patching (paper section 2.3.1): the 6048 x 4024 photos are cut into 4 rows x 5 columns of
1300 x 1300 patches at evenly spaced integer corners (neighbours overlap slightly); a patch's
camera is the photo's camera with the principal point shifted by the corner.
"""

from __future__ import annotations

import itertools

import ml_collections
import numpy as np

from gsplat_jax import camera as camera_lib
from gsplat_jax.camera import Camera

# The order of the grid axes in `orbit_parameters` (the last one varies fastest).
ORBIT_AXES = ("height_m", "roll_deg", "pitch_deg", "yaw_deg", "distance_m")


def default_config() -> ml_collections.ConfigDict:
    """The paper's orbit grid and image (see the module docstring). Ranges are (first, last)."""
    c = ml_collections.ConfigDict()
    c.height_m = (-0.5, 0.7)
    c.height_steps = 3
    c.roll_deg = (-90.0, 90.0)
    c.roll_steps = 7
    c.pitch_deg = (-45.0, 45.0)
    c.pitch_steps = 3
    c.yaw_deg = (0.0, 360.0)
    c.yaw_steps = 32
    c.yaw_endpoint = False  # 360 degrees is yaw 0 again
    c.distance_m = (2.7, 3.2)
    c.distance_steps = 2
    c.image_size = 1300
    c.focal_px = 24.0 / 35.9 * 6048.0
    # Multiplies image size and focal (e.g. 0.25 renders 325 x 325 with the same field of view).
    c.scale = 1.0
    return c


def _steps(bounds, steps: int, endpoint: bool = True) -> np.ndarray:
    lo, hi = (float(b) for b in bounds)
    if steps < 1:
        raise ValueError(f"orbit grid: steps must be >= 1, got {steps}")
    if steps == 1:
        return np.asarray([(lo + hi) / 2 if endpoint else lo])
    return np.linspace(lo, hi, int(steps), endpoint=endpoint)


def orbit_parameters(config) -> np.ndarray:
    """[V, 5] (height m, roll deg, pitch deg, yaw deg, distance m) of every view, in the order
    of ORBIT_AXES with the last axis varying fastest (V = product of the step counts)."""
    axes = [
        _steps(config.height_m, config.height_steps),
        _steps(config.roll_deg, config.roll_steps),
        _steps(config.pitch_deg, config.pitch_steps),
        _steps(config.yaw_deg, config.yaw_steps, bool(config.yaw_endpoint)),
        _steps(config.distance_m, config.distance_steps),
    ]
    return np.asarray(list(itertools.product(*axes)), np.float64)


def orbit_intrinsics(config) -> tuple[np.ndarray, int, int]:
    """(K [3, 3], width, height) of the orbit views: square, principal point at the centre."""
    size = int(round(float(config.image_size) * float(config.scale)))
    if size < 1:
        raise ValueError(f"orbit views: image size {size} px is empty")
    f = float(config.focal_px) * float(config.scale)
    return camera_lib.intrinsics(f, f, size / 2.0, size / 2.0).astype(np.float64), size, size


def _roll(deg: float) -> np.ndarray:
    """[4, 4] turn of the camera about its optical (z) axis: its x axis turns by `deg` towards
    its y axis (right towards down)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    m = np.eye(4)
    m[:2, :2] = [[c, s], [-s, c]]
    return m


def orbit_cameras(tree_center, config) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The orbit grid around one tree.

    Args:
      tree_center: [3] the tree origin (world, metres).
      config: `default_config()` or a variant.

    Returns:
      cam_from_world [V, 4, 4] (float64, rows in `orbit_parameters` order), K [3, 3], width,
      height.
    """
    center = np.asarray(tree_center, np.float64).reshape(3)
    params = orbit_parameters(config)
    K, width, height = orbit_intrinsics(config)
    out = np.empty((len(params), 4, 4), np.float64)
    cache: dict[tuple, np.ndarray] = {}
    for i, (h, roll, pitch, yaw, dist) in enumerate(params):
        key = (h, pitch, yaw, dist)
        if key not in cache:
            p, y = np.radians(pitch), np.radians(yaw)
            forward = np.asarray([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), -np.sin(p)])
            target = center + [0.0, 0.0, h]
            pose = np.asarray(camera_lib.look_at(target - dist * forward, target), np.float64)
            u, _, vt = np.linalg.svd(pose[:3, :3])  # look_at works in float32
            rot = u @ vt
            pose[:3, :3] = rot
            pose[:3, 3] = -rot @ (target - dist * forward)
            cache[key] = pose
        out[i] = _roll(roll) @ cache[key]
    return out, K, width, height


def patch_grid(width: int, height: int, rows: int, cols: int, patch_size: int) -> list:
    """Top-left corners (x0, y0) of rows x cols square patches evenly spread over the image,
    row-major. The first and last patch of a row (column) touch the image borders; a single
    row (column) is centred. E.g. 6048 x 4024, 4 x 5, 1300: x0 in (0, 1187, 2374, 3561, 4748),
    y0 in (0, 908, 1816, 2724)."""
    if patch_size > width or patch_size > height:
        raise ValueError(f"patch of {patch_size} px does not fit a {width} x {height} image")
    if rows < 1 or cols < 1:
        raise ValueError(f"patch grid needs rows, cols >= 1, got {rows} x {cols}")

    def corners(extent: int, n: int) -> list:
        if n == 1:
            return [(extent - patch_size) // 2]
        return [int(round(k * (extent - patch_size) / (n - 1))) for k in range(n)]

    return [(x, y) for y in corners(height, rows) for x in corners(width, cols)]


def patch_camera(camera: Camera, x0: int, y0: int, size: int) -> Camera:
    """The camera of the size x size patch whose top-left corner is photo pixel (x0, y0): same
    pose, principal point shifted (a point's patch pixel + (x0, y0) is its photo pixel)."""
    K = np.asarray(camera.K, np.float64)
    return Camera(
        K=camera_lib.crop_intrinsics(K, float(x0), float(y0)),
        cam_from_world=np.asarray(camera.cam_from_world, np.float64),
        width=int(size),
        height=int(size),
    )


def crop_image(image: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """The size x size patch of image [H, W, ...] at corner (x0, y0)."""
    h, w = image.shape[:2]
    if x0 < 0 or y0 < 0 or x0 + size > w or y0 + size > h:
        raise ValueError(f"patch ({x0}, {y0}) of {size} px leaves the {w} x {h} image")
    return image[y0 : y0 + size, x0 : x0 + size]
