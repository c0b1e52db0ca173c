"""The capture of the synthetic orchard: trajectory, exact visibility, COLMAP model, montages.

The trajectory follows the paper's acquisition (Section 2.1.1): photos taken while walking around
the set of trees at several heights, pitch and yaw varied at each height, several trees in most
images. The COLMAP model holds the true poses and intrinsics (PINHOLE) and 3D points sampled on
the surfaces seen in the photos, each with its colour and its exact 2D observations in every
photo that sees it unoccluded (tracks), so that it is a valid reconstruction for the trainer.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from gsplat_jax import camera
from orchard import synthetic_render as sr
from orchard import synthetic_world as sw


@dataclasses.dataclass(frozen=True)
class Photo:
    """One photo of the capture: file name, K [3, 3], cam_from_world [4, 4], size in pixels."""

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int


def intrinsics_for(cc) -> np.ndarray:
    """K [3, 3] of config.capture: focal from the lens and sensor width, centred principal point."""
    f = cc.focal_mm / cc.sensor_width_mm * cc.width
    return np.asarray(camera.intrinsics(f, f, cc.width / 2, cc.height / 2), np.float64)


def _loop(frac: float, x0: float, x1: float, r: float, turn_weight: float):
    """Point [2] and inward unit normal [2] at a fraction of the stadium loop at distance r
    around the segment x0..x1 (on y = 0); 0 is the middle of the -y side, counter-clockwise.

    The loop is parametrised by straight length plus turn_weight times the length of the
    half circles round the ends, so turn_weight > 1 puts photos closer together where the view
    turns round the end trees."""
    length = x1 - x0
    xm = (x0 + x1) / 2
    arc = turn_weight * np.pi * r
    s = (frac % 1.0) * (2 * length + 2 * arc)
    if s < length / 2:
        return np.array([xm + s, -r]), np.array([0.0, 1.0])
    s -= length / 2
    if s < arc:
        a = -np.pi / 2 + np.pi * s / arc
        d = np.array([np.cos(a), np.sin(a)])
        return np.array([x1, 0.0]) + r * d, -d
    s -= arc
    if s < length:
        return np.array([x1 - s, r]), np.array([0.0, -1.0])
    s -= length
    if s < arc:
        a = np.pi / 2 + np.pi * s / arc
        d = np.array([np.cos(a), np.sin(a)])
        return np.array([x0, 0.0]) + r * d, -d
    s -= arc
    return np.array([x0 + s, -r]), np.array([0.0, 1.0])


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def trajectory(cc, row_x, seed: int) -> list[Photo]:
    """Photos on one loop around the row per height (config.capture), ordered as walked."""
    rng = np.random.default_rng([seed, 9])
    K = intrinsics_for(cc)
    x0, x1 = float(np.min(row_x)), float(np.max(row_x))
    levels = len(cc.heights_m)
    counts = [cc.num_photos // levels + (k < cc.num_photos % levels) for k in range(levels)]
    if len(cc.pitch_deg) != levels:
        raise ValueError("capture.pitch_deg needs one base pitch per entry of capture.heights_m")
    photos = []
    for k, (h, n) in enumerate(zip(cc.heights_m, counts, strict=True)):
        for i in range(n):
            frac = cc.arc[0] + (cc.arc[1] - cc.arc[0]) * (i + 0.5 + 0.5 * k / levels) / n
            dist = cc.distance_m + np.clip(rng.normal(0, cc.distance_jitter_m), -0.3, 0.3)
            p, inward = _loop(frac, x0, x1, dist, cc.turn_weight)
            tangent = np.array([-inward[1], inward[0]])
            p = p + tangent * rng.normal(0, cc.position_jitter_m)
            eye = np.array([p[0], p[1], h + rng.normal(0, cc.position_jitter_m)])
            phase = 2 * np.pi * cc.swing_cycles * frac
            yaw = cc.yaw_swing_deg * np.sin(phase) + rng.uniform(-1, 1) * cc.yaw_jitter_deg
            pitch = cc.pitch_deg[k] + cc.pitch_swing_deg * np.cos(phase)
            pitch = np.deg2rad(pitch + rng.uniform(-1, 1) * cc.pitch_jitter_deg)
            roll = rng.uniform(-1, 1) * cc.roll_jitter_deg
            fwd = _rot_z(yaw)[:2, :2] @ inward
            direction = np.array([*(np.cos(pitch) * fwd), np.sin(pitch)])
            pose = np.asarray(camera.look_at(eye, eye + direction, (0.0, 0.0, 1.0)), np.float64)
            u, _, vt = np.linalg.svd(pose[:3, :3])  # look_at works in float32: re-orthonormalise
            rot = _rot_z(roll) @ (u @ vt)
            pose = np.eye(4)
            pose[:3, :3] = rot
            pose[:3, 3] = -rot @ eye
            name = f"img_{len(photos):04d}.png"
            photos.append(Photo(name, K, pose, int(cc.width), int(cc.height)))
    return photos


def visibility(renderer: sr.Renderer, render: sr.Render, photo: Photo) -> list[dict]:
    """Exact visibility of every annotated fruit whose projection covers a pixel centre.

    pixels: the fruit rendered alone; visible_pixels: of those, pixels where the full render's
    instance buffer shows this fruit; occlusion = 1 - visible/pixels; bbox [x0, y0, x1, y1]
    (end exclusive) of the fruit-alone mask.
    """
    out = []
    for slot in range(renderer.world.num_fruits):
        res = fruit_visibility(renderer, render, slot, photo)
        if res is not None:
            out.append(dict(image=photo.name, fruit_id=slot, **res))
    return out


def fruit_visibility(renderer: sr.Renderer, render: sr.Render, slot: int, photo) -> dict | None:
    """One fruit's exact visibility in a render (see `visibility`): dict of pixels,
    visible_pixels, occlusion, bbox; None where no pixel centre of the image sees it alone.
    photo: anything with K, cam_from_world, width, height."""
    res = renderer.fruit_mask(slot, photo.K, photo.cam_from_world, photo.width, photo.height)
    if res is None:
        return None
    (x0, y0, x1, y1), mask = res
    vis = (render.fruit[y0:y1, x0:x1] == slot) & mask
    pixels, visible = int(mask.sum()), int(vis.sum())
    ys, xs = np.nonzero(mask)
    return dict(
        pixels=pixels,
        visible_pixels=visible,
        occlusion=round(1.0 - visible / pixels, 6),
        bbox=[
            int(x0 + xs.min()),
            int(y0 + ys.min()),
            int(x0 + xs.max()) + 1,
            int(y0 + ys.max()) + 1,
        ],
    )


def sample_points(rng, renderer: sr.Renderer, render: sr.Render, photo: Photo, n, max_depth):
    """n surface points seen through random pixel centres of a photo (depth <= max_depth).

    Returns points [n, 3] world, colours [n, 3] uint8 (the photo's pixels), normals [n, 3]
    (face normals turned towards this camera)."""
    ok = np.nonzero((render.depth.ravel() > 0) & (render.depth.ravel() <= max_depth))[0]
    if len(ok) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3))
    pick = np.sort(rng.choice(ok, size=min(n, len(ok)), replace=False))
    uv = np.stack([pick % photo.width + 0.5, pick // photo.width + 0.5], -1).astype(np.float64)
    o, d = sr.camera_rays(photo.K, photo.cam_from_world, uv)
    pts = o + render.depth.ravel()[pick, None].astype(np.float64) * d
    fn = renderer.face_normals[render.face.ravel()[pick]].astype(np.float64)
    fn = np.where((np.sum(fn * d, -1) > 0)[:, None], -fn, fn)
    return pts, render.rgb.reshape(-1, 3)[pick], fn


def observations(renderer: sr.Renderer, points, normals, photos, tolerance):
    """Exact 2D observations: for each photo, (point indices [k], uv [k, 2]) of the points
    that project inside it, face its camera and are not occluded (a ray from the camera centre
    reaches them within `tolerance` metres)."""
    out = []
    for ph in photos:
        pose = ph.cam_from_world
        pc = points @ pose[:3, :3].T + pose[:3, 3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z, 1e-9)[:, None] * [ph.K[0, 0], ph.K[1, 1]] + [
            ph.K[0, 2],
            ph.K[1, 2],
        ]
        centre = camera.camera_center(pose)
        inside = (
            (z > 0.05)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < ph.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < ph.height)
            & (np.sum(normals * (centre - points), -1) > 0)
        )
        idx = np.nonzero(inside)[0]
        d = points[idx] - centre
        dist = np.linalg.norm(d, axis=-1)
        face, t, _, _ = renderer.trace(
            np.broadcast_to(centre, d.shape), d, tfar=(1.0 + tolerance / dist).astype(np.float32)
        )
        seen = (face < 0) | (t >= 1.0 - tolerance / dist)
        out.append((idx[seen], uv[idx[seen]]))
    return out


def write_colmap(path, photos: list[Photo], points, colors, obs, min_track_length=2) -> dict:
    """Writes the COLMAP model (binary) of the true cameras and the observed points; keeps the
    points seen in >= min_track_length photos. Returns counts."""
    import pycolmap

    p0 = photos[0]
    if any(not np.array_equal(p.K, p0.K) or (p.width, p.height) != (p0.width, p0.height)
           for p in photos):  # fmt: skip
        raise ValueError("write_colmap: all photos must share one camera")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model="PINHOLE",
        width=p0.width,
        height=p0.height,
        params=[p0.K[0, 0], p0.K[1, 1], p0.K[0, 2], p0.K[1, 2]],
        camera_id=1,
    )
    rec.add_camera_with_trivial_rig(cam)
    tracks: dict[int, list] = {}
    for image_id, (ph, (idx, uv)) in enumerate(zip(photos, obs, strict=True), start=1):
        pts2d = pycolmap.Point2DList([pycolmap.Point2D(np.asarray(q, np.float64)) for q in uv])
        img = pycolmap.Image(name=ph.name, points2D=pts2d, camera_id=1, image_id=image_id)
        pose = pycolmap.Rigid3d(
            pycolmap.Rotation3d(ph.cam_from_world[:3, :3]), ph.cam_from_world[:3, 3]
        )
        rec.add_image_with_trivial_frame(img, pose)
        for k, pid in enumerate(idx):
            tracks.setdefault(int(pid), []).append((image_id, k))
    kept = 0
    for pid in sorted(tracks):
        elems = tracks[pid]
        if len(elems) < min_track_length:
            continue
        track = pycolmap.Track()
        for image_id, k in elems:
            track.add_element(image_id, k)
        rec.add_point3D(points[pid], track, np.asarray(colors[pid], np.uint8))
        kept += 1
    rec.update_point_3d_errors()
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))
    return dict(points3D=kept, observations=int(rec.compute_num_observations()))


def instance_colors(render: sr.Render) -> np.ndarray:
    """[H, W, 3] uint8 view of the instance buffer: fruits in bright hashed colours, each tree's
    wood and leaves in a muted tint of its own, ground dark, sky black, everything else grey."""
    h = (render.fruit.astype(np.int64) * 2654435761) % (1 << 24)
    fruit_rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1)
    fruit_rgb = (96 + fruit_rgb * 159 // 255).astype(np.uint8)
    t = np.maximum(render.tree, 0)
    tree_rgb = np.stack([40 + (t * 67) % 90, 70 + (t * 41) % 80, 40 + (t * 97) % 90], -1)
    out = np.full(render.rgb.shape, 110, np.uint8)
    out[render.material == sw.GROUND] = (45, 40, 35)
    out[render.material == sw.SKY] = (0, 0, 0)
    out[render.tree >= 0] = tree_rgb[render.tree >= 0]
    out[render.fruit >= 0] = fruit_rgb[render.fruit >= 0]
    return out


def montage(images: list[np.ndarray], columns: int, thumb_width: int) -> np.ndarray:
    """Grid [rows*h, columns*w, 3] of resized images (left to right, top to bottom)."""
    h0, w0 = images[0].shape[:2]
    tw, th = int(thumb_width), int(round(thumb_width * h0 / w0))
    thumbs = [cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA) for im in images]
    rows = -(-len(thumbs) // columns)
    grid = np.zeros((rows * th, columns * tw, 3), np.uint8)
    for k, im in enumerate(thumbs):
        r, c = divmod(k, columns)
        grid[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = im
    return grid
