"""Oriented 3D boxes and the fruit axis, for numpy and jax (`xnp`).

Conventions (DESIGN.md): a box is centre [3], size [3] (full extents along the box axes) and
rotation [3, 3] whose columns are the box axes in the frame the box is expressed in; the first
column is the fruit axis (unit vector from the fruit centre towards the calyx). Pitch p and yaw y
of an axis v: v = (cos p cos y, cos p sin y, -sin p); roll is undefined and 0.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Boxes:
    """Oriented boxes. centers: [..., 3]; sizes: [..., 3] full extents; rotations: [..., 3, 3]
    (columns = box axes, first column = fruit axis)."""

    centers: jax.Array
    sizes: jax.Array
    rotations: jax.Array

    @property
    def axes(self):
        """[..., 3] fruit axes (the first rotation column)."""
        return self.rotations[..., :, 0]


def _normalize(v, xnp, eps=1e-12):
    n = xnp.sqrt(xnp.sum(v * v, axis=-1, keepdims=True))
    return v / xnp.maximum(n, eps)


def rotation_from_axis(axis, xnp=np):
    """Deterministic right-handed rotation whose first column is `axis`.

    axis: [..., 3] (normalised here) -> [..., 3, 3]. The second column is the unit vector
    perpendicular to the axis in the plane of the axis and the helper direction (0, 0, 1), or
    (0, 1, 0) when the axis is within ~8 degrees of (0, 0, +-1); the third is their cross
    product. Any rotation about the axis describes the same fruit; this one is the canonical
    choice used for labels.
    """
    a = _normalize(xnp.asarray(axis), xnp)
    near_pole = xnp.abs(a[..., 2:3]) > 0.99
    helper = xnp.where(
        near_pole, xnp.asarray([0.0, 1.0, 0.0], a.dtype), xnp.asarray([0.0, 0.0, 1.0], a.dtype)
    )
    b = _normalize(helper - xnp.sum(helper * a, axis=-1, keepdims=True) * a, xnp)
    c = xnp.cross(a, b)
    return xnp.stack([a, b, c], axis=-1)


def pitch_yaw_from_axis(axis, xnp=np):
    """axis: [..., 3] -> (pitch [...], yaw [...]) in radians, v = (cos p cos y, cos p sin y,
    -sin p). Yaw is in (-pi, pi]; at the poles (|v_z| = 1) yaw is 0."""
    a = _normalize(xnp.asarray(axis), xnp)
    pitch = xnp.arcsin(xnp.clip(-a[..., 2], -1.0, 1.0))
    horizontal = xnp.hypot(a[..., 0], a[..., 1]) > 1e-9
    yaw = xnp.where(horizontal, xnp.arctan2(a[..., 1], a[..., 0]), 0.0)
    return pitch, yaw


def axis_from_pitch_yaw(pitch, yaw, xnp=np):
    """(pitch [...], yaw [...]) radians -> unit axis [..., 3]."""
    cp = xnp.cos(pitch)
    return xnp.stack([cp * xnp.cos(yaw), cp * xnp.sin(yaw), -xnp.sin(pitch)], axis=-1)


def angle_between(a, b, xnp=np):
    """Angle in degrees between vectors a [..., 3] and b [..., 3] (NaN-safe, clipped)."""
    cos = xnp.sum(_normalize(a, xnp) * _normalize(b, xnp), axis=-1)
    return xnp.degrees(xnp.arccos(xnp.clip(cos, -1.0, 1.0)))


def wrap_degrees(d, xnp=np):
    """Wraps angle differences in degrees into [-180, 180)."""
    return (d + 180.0) % 360.0 - 180.0


def transform_boxes(boxes: Boxes, frame_from_world, xnp=np) -> Boxes:
    """Expresses boxes (world frame) in another frame. frame_from_world: [4, 4] rigid."""
    rot = frame_from_world[:3, :3]
    return Boxes(
        centers=boxes.centers @ rot.T + frame_from_world[:3, 3],
        sizes=boxes.sizes,
        rotations=xnp.einsum("ij,...jk->...ik", rot, boxes.rotations),
    )
