"""Tiny synthetic datasets for the dataset tests: hand-made labels, random 6 x 8 images."""

import numpy as np

from freshnet_jax.geometry import axis_from_pitch_yaw, rotation_from_axis
from orchard.dataset import DatasetWriter, Labels


def make_labels(
    occlusion, tree=0, pitch_deg=None, yaw_deg=None, first_id=0, truncation=None
) -> Labels:
    """L labels with the given occlusions [L] (and pitch/yaw in degrees, default 0; truncation
    [L], default 0), the other fields made up but consistent (axis from pitch/yaw, rotation
    from axis)."""
    occ = np.asarray(occlusion, np.float64).reshape(-1)
    n = len(occ)
    pitch = np.radians(np.zeros(n) if pitch_deg is None else np.asarray(pitch_deg, float))
    yaw = np.radians(np.zeros(n) if yaw_deg is None else np.asarray(yaw_deg, float))
    axis = axis_from_pitch_yaw(pitch, yaw).reshape(n, 3)
    i = np.arange(n, dtype=float)
    return Labels(
        fruit_id=np.arange(first_id, first_id + n),
        tree=np.full(n, tree),
        bbox2d=np.stack([i, i + 0.5, i + 2.25, i + 3.125], -1).reshape(n, 4),
        center=np.stack([0.1 * i, -0.2 * i, 2.0 + i], -1).reshape(n, 3),
        size=np.tile([0.08, 0.075, 0.07], (n, 1)),
        rotation=rotation_from_axis(axis).reshape(n, 3, 3),
        axis=axis,
        pitch=pitch,
        yaw=yaw,
        calyx_uv=np.stack([i + 0.5, 2 * i + 1.5], -1).reshape(n, 2),
        calyx_visible=occ < 0.5,
        occlusion=occ,
        fruit_px=np.arange(10, 10 + n),
        truncation=np.zeros(n) if truncation is None else np.asarray(truncation, np.float64),
    )


def camera(seed: int, width: int = 8, height: int = 6):
    """A made-up K [3, 3] and cam_from_world [4, 4] with non-round float entries."""
    rng = np.random.default_rng(seed)
    K = np.array([[7.3 + rng.random(), 0, width / 2 + 0.1], [0, 7.1, height / 2 - 0.2], [0, 0, 1]])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, rng.normal(size=3)
    return K, pose


def write_tiny(path, specs, source="original", trees=None, name="tiny"):
    """Writes a dataset of one sample per spec (id, split, tree, occlusions [L]); images and
    depths random from the id's index. Returns {id: (rgb, depth, K, pose, labels)}."""
    trees = trees or {"train": [1, 2], "val": [3], "test": [0]}
    written = {}
    with DatasetWriter(path, name, source, {"made_by": "tests"}, trees) as w:
        for k, (sid, split, tree, occ) in enumerate(specs):
            rng = np.random.default_rng(k)
            rgb = rng.integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
            depth = rng.uniform(0.3, 9.0, size=(6, 8))
            depth[0, 0] = 0.0
            K, pose = camera(k)
            labels = make_labels(occ, tree, first_id=100 * k)
            w.add(sid, split, tree, source, rgb, depth, K, pose, labels, origin=f"photo{k}.jpg")
            written[sid] = (rgb, depth, K, pose, labels)
    return written
