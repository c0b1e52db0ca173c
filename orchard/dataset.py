"""Datasets on disk (DESIGN.md "Dataset on disk"): the one writer and the one reader.

DATASET/
  dataset.json       name, source ('original' | 'rendered' | 'mixed'), splits, trees, config
  samples.jsonl      id, split, tree, source, image, depth, K, cam_from_world, width, height
  images/ID.png      RGB uint8
  depth/ID.png       uint16 mm (0 = no depth)
  labels/ID.json     list of instances (see `Labels`)
"""

from __future__ import annotations

import dataclasses

import numpy as np

LABEL_FIELDS = (
    "fruit_id",
    "tree",
    "bbox2d",
    "center",
    "size",
    "rotation",
    "axis",
    "pitch",
    "yaw",
    "calyx_uv",
    "calyx_visible",
    "occlusion",
    "fruit_px",
)


@dataclasses.dataclass
class Labels:
    """The labels of one image, L instances, camera frame (metres, radians, pixels).

    Attributes:
      fruit_id: [L] int.
      tree: [L] int.
      bbox2d: [L, 4] float x0, y0, x1, y1 (pixels, clipped to the image).
      center: [L, 3] box centre.
      size: [L, 3] full extents along the box axes.
      rotation: [L, 3, 3] box axes as columns, first column = fruit axis.
      axis: [L, 3] unit fruit axis (centre -> calyx).
      pitch: [L] and yaw: [L] of the axis (freshnet_jax.geometry.pitch_yaw_from_axis).
      calyx_uv: [L, 2] calyx pixel (continuous, pixel centres at +0.5).
      calyx_visible: [L] bool, the calyx pixel is inside the image and not occluded.
      occlusion: [L] float in [0, 1], occluded fruit pixels / fruit pixels inside the image.
      fruit_px: [L] int, fruit pixels inside the image.
    """

    fruit_id: np.ndarray
    tree: np.ndarray
    bbox2d: np.ndarray
    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    axis: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray
    calyx_uv: np.ndarray
    calyx_visible: np.ndarray
    occlusion: np.ndarray
    fruit_px: np.ndarray

    def __len__(self) -> int:
        return int(len(self.fruit_id))

    def select(self, mask) -> Labels:
        """The instances where `mask` [L] (bool or index array) holds."""
        return Labels(**{k: np.asarray(getattr(self, k))[mask] for k in LABEL_FIELDS})

    def to_json(self) -> list[dict]:
        """One dict per instance, the labels/ID.json layout."""
        out = []
        for i in range(len(self)):
            row = {}
            for k in LABEL_FIELDS:
                v = np.asarray(getattr(self, k))[i]
                row[k] = v.tolist() if v.ndim else v.item()
            out.append(row)
        return out

    @staticmethod
    def from_json(rows: list[dict]) -> Labels:
        """Inverse of `to_json`; an empty list gives empty arrays of the right shapes."""
        shapes = dict(
            bbox2d=(4,), center=(3,), size=(3,), rotation=(3, 3), axis=(3,), calyx_uv=(2,)
        )
        dtypes = dict(fruit_id=np.int64, tree=np.int64, calyx_visible=bool, fruit_px=np.int64)
        return Labels(
            **{
                k: np.asarray([r[k] for r in rows], dtypes.get(k, np.float64)).reshape(
                    (len(rows),) + shapes.get(k, ())
                )
                for k in LABEL_FIELDS
            }
        )

    @staticmethod
    def empty() -> Labels:
        return Labels.from_json([])
