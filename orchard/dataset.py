"""Datasets on disk (DESIGN.md "Dataset on disk"): the one writer and the one reader.

DATASET/
  dataset.json       version, name, source ('original' | 'rendered' | 'mixed'), splits,
                     trees {split: [tree ids]}, config, num_samples / num_labels {split: n},
                     provenance (subsample / mix only: what was done, from which parents)
  samples.jsonl      one `Sample` a line: id, split, tree, source, image, depth, K [3][3],
                     cam_from_world [4][4], width, height, origin
  images/ID.png      RGB uint8 (8-bit PNG)
  depth/ID.png       uint16 mm (0 = no depth)
  labels/ID.json     list of instances, ALL of them with their occlusion (see `Labels`)

Labels are never filtered on disk: the occlusion limit is applied when reading
(`filter_occlusion`, `Dataset.labels(sample, max_occlusion)`), so one dataset serves every limit
of the occlusion experiment. `DatasetWriter` builds a dataset in a temporary sibling folder and
renames it into place only on a clean exit. orchard/dataset_sampling.py builds the training sets of
the dataset-size experiment from datasets; orchard/dataset_stats.py describes them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import shutil
import tempfile

import cv2
import numpy as np

from freshnet_jax.geometry import box_truncation, rotation_from_axis
from gsplat_jax.io import atomic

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
    "truncation",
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
      truncation: [L] float in [0, 1], the fraction of the fruit's image outside the image
        (`freshnet_jax.geometry.box_truncation` of its box): the occlusion rate counts pixels
        inside the image only, so a fruit mostly outside the frame can read unoccluded.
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
    truncation: np.ndarray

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
        """Inverse of `to_json`; an empty list gives empty arrays of the right shapes. Rows
        written before `truncation` existed read it as NaN (`Dataset.labels` computes it)."""
        rows = [r if "truncation" in r else dict(r, truncation=np.nan) for r in rows]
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


FORMAT_VERSION = 1
SOURCES = ("original", "rendered", "mixed")
SAMPLE_FIELDS = ("id", "split", "tree", "source", "image", "depth", "K", "cam_from_world")
SAMPLE_FIELDS += ("width", "height")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def truncation(labels: Labels, sample: Sample) -> np.ndarray:
    """[L] `Labels.truncation` of labels in `sample`'s camera (K, width, height)."""
    args = labels.center, labels.size, labels.rotation, sample.K, sample.width, sample.height
    return box_truncation(*args)


def filter_occlusion(labels: Labels, max_occlusion: float | None) -> Labels:
    """The instances with occlusion <= `max_occlusion` (None keeps all)."""
    if max_occlusion is None:
        return labels
    return labels.select(np.asarray(labels.occlusion) <= max_occlusion)


@dataclasses.dataclass(frozen=True, eq=False)
class Sample:
    """One image of a dataset (a line of samples.jsonl).

    Attributes:
      id: unique name; the files are images/ID.png, depth/ID.png, labels/ID.json.
      split: 'train' | 'val' | 'test' (any name listed in dataset.json "splits").
      tree: id of the tree the image shows (every split is a set of trees).
      source: 'original' (photo) or 'rendered' (novel view).
      image, depth: paths relative to the dataset folder.
      K: [3, 3] intrinsics (pixel centres at +0.5). cam_from_world: [4, 4] world -> camera.
      width, height: image size in pixels.
      origin: where it came from (photo name, view index, patch), free text.
    """

    id: str
    split: str
    tree: int
    source: str
    image: str
    depth: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    origin: str = ""

    @staticmethod
    def new(sample_id, split, tree, source, K, cam_from_world, width, height, origin) -> Sample:
        """A sample with the standard file names images/ID.png and depth/ID.png."""
        K, pose = np.asarray(K, np.float64), np.asarray(cam_from_world, np.float64)
        image, depth = f"images/{sample_id}.png", f"depth/{sample_id}.png"
        args = (sample_id, split, int(tree), source, image, depth, K, pose, width, height)
        return Sample(*args, str(origin))

    @property
    def labels_file(self) -> str:
        """labels/ID.json, relative to the dataset folder."""
        return f"labels/{self.id}.json"

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in SAMPLE_FIELDS + ("origin",)}
        d["K"] = np.asarray(self.K, np.float64).tolist()
        d["cam_from_world"] = np.asarray(self.cam_from_world, np.float64).tolist()
        return d


def _check_labels(labels: Labels, where: str) -> None:
    n = len(labels)
    shapes = dict(bbox2d=(4,), center=(3,), size=(3,), rotation=(3, 3), axis=(3,), calyx_uv=(2,))
    for k in LABEL_FIELDS:
        shape = np.shape(getattr(labels, k))
        if shape != (n,) + shapes.get(k, ()):
            raise ValueError(
                f"{where}: labels.{k} has shape {shape}, expected {(n,) + shapes.get(k, ())}"
            )
    for k in ("occlusion", "truncation"):
        v = np.asarray(getattr(labels, k), np.float64)
        if n and not (np.all(np.isfinite(v)) and v.min() >= 0.0 and v.max() <= 1.0):
            raise ValueError(f"{where}: {k} must lie in [0, 1], got {v}")
    # Each box takes the canonical roll about its axis (geometry.canonical_boxes): the network's
    # boxes take it, and the augmentations rebuild it from the axis.
    canonical = rotation_from_axis(np.asarray(labels.axis, np.float64).reshape(n, 3))
    error = np.abs(np.asarray(labels.rotation, np.float64) - canonical).reshape(n, 9)
    bad = np.flatnonzero(error.max(axis=1, initial=0.0) > 1e-5)
    if len(bad):
        raise ValueError(
            f"{where}: labels {bad.tolist()} have a rotation that is not "
            "geometry.rotation_from_axis(axis), the canonical roll of their axis (make the "
            "boxes with geometry.canonical_boxes; datasets written before it was the rule must "
            "be built again)"
        )


def _matrix(value, shape, where: str) -> np.ndarray:
    m = np.asarray(value, np.float64)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: expected a finite {shape} matrix, got shape {m.shape}")
    return m


def _intrinsics(value, where: str) -> np.ndarray:
    """K [3, 3] of a pinhole camera (fx, fy > 0, K[1, 0] = 0, last row 0 0 1), else a
    ValueError naming `where`: a singular K would fail far from the file, in a back-projection."""
    K = _matrix(value, (3, 3), where)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0, 0, 1])):
        raise ValueError(
            f"{where}: not a pinhole intrinsic matrix (fx, fy > 0, K[1][0] = 0, last row "
            f"0 0 1), got {K.tolist()}"
        )
    return K


def _png_header(path: pathlib.Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, without decoding."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e})") from e
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG file")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return width, height, head[24], head[25]


def _json_default(o):
    if isinstance(o, np.generic | np.ndarray):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _link_or_copy(src: pathlib.Path, dst: pathlib.Path) -> None:
    """Hard link (same file system) or a copy; never re-encodes."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


class DatasetWriter:
    """Writes one dataset folder atomically.

        with DatasetWriter(path, "orig", "original", config, {"train": [1, 2], "test": [0]}) as w:
            w.add("img0_t1", "train", 1, "original", rgb, depth_m, K, cam_from_world, labels)

    Everything goes into a temporary sibling folder; a clean exit of the `with` block renames it
    onto `path` (replacing an older dataset there); an exception removes it and leaves any older
    dataset at `path` intact. `path` must be absent or hold a dataset (a dataset.json).

    Args:
      path: the dataset folder.
      name: dataset name. source: 'original' | 'rendered' | 'mixed'.
      config: JSON-serialisable dict of how it was made (stored as dataset.json "config").
      trees: {split: [tree ids]}; a tree may belong to one split only.
      provenance: optional dict (subsample / mix record what they did here).
    """

    def __init__(self, path, name: str, source: str, config, trees: dict, provenance=None):
        self.path = pathlib.Path(path)
        if source not in SOURCES:
            raise ValueError(f"{self.path}: source must be one of {SOURCES}, got {source!r}")
        listed = [int(t) for ids in trees.values() for t in ids]
        if len(set(listed)) != len(listed):
            raise ValueError(f"{self.path}: a tree is listed twice (splits are by tree): {trees}")
        self.info = dict(
            version=FORMAT_VERSION,
            name=name,
            source=source,
            splits=list(trees),
            trees={s: sorted(int(t) for t in ids) for s, ids in trees.items()},
            config=dict(config or {}),
        )
        if provenance is not None:
            self.info["provenance"] = provenance
        json.dumps(self.info, default=_json_default)  # fail now, not at the end of a long build
        self._tmp: pathlib.Path | None = None
        self._samples: list[Sample] = []
        self._ids: set[str] = set()
        self._num_labels = {s: 0 for s in trees}

    def __enter__(self) -> DatasetWriter:
        if self.path.exists() and not (self.path / "dataset.json").is_file():
            raise ValueError(f"{self.path}: exists and is no dataset (no dataset.json); kept")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = pathlib.Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent)
        )
        for sub in ("images", "depth", "labels"):
            (self._tmp / sub).mkdir()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        tmp, self._tmp = self._tmp, None
        if exc_type is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        try:
            self._commit(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return False

    def _commit(self, tmp: pathlib.Path) -> None:
        lines = [json.dumps(s.to_json()) + "\n" for s in self._samples]
        (tmp / "samples.jsonl").write_text("".join(lines))
        info = dict(self.info)
        info["num_samples"] = {s: sum(x.split == s for x in self._samples) for s in info["splits"]}
        info["num_labels"] = dict(self._num_labels)
        (tmp / "dataset.json").write_text(json.dumps(info, indent=1, default=_json_default) + "\n")
        atomic.replace_folder(tmp, self.path)

    def _begin(self, sample_id: str, split: str, tree: int, source: str) -> pathlib.Path:
        if self._tmp is None:
            raise RuntimeError(f"{self.path}: DatasetWriter.add* must be called inside `with`")
        where = f"{self.path}: sample {sample_id!r}"
        if not isinstance(sample_id, str) or not _ID_RE.match(sample_id):
            raise ValueError(f"{where}: ids must match {_ID_RE.pattern} (they name files)")
        if sample_id in self._ids:
            raise ValueError(f"{where}: duplicate sample id")
        if split not in self.info["trees"]:
            raise ValueError(f"{where}: unknown split {split!r}, dataset has {self.info['splits']}")
        if int(tree) not in self.info["trees"][split]:
            raise ValueError(
                f"{where}: tree {tree} is not in split {split!r} "
                f"(trees {self.info['trees'][split]})"
            )
        if source not in ("original", "rendered") or self.info["source"] not in ("mixed", source):
            raise ValueError(f"{where}: source {source!r} in a {self.info['source']!r} dataset")
        return self._tmp

    def _finish(self, sample: Sample, labels: Labels) -> Sample:
        where = f"{self.path}: sample {sample.id!r}"
        _check_labels(labels, where)
        _intrinsics(sample.K, where + " K")
        _matrix(sample.cam_from_world, (4, 4), where + " cam_from_world")
        (self._tmp / sample.labels_file).write_text(json.dumps(labels.to_json()))
        self._ids.add(sample.id)
        self._samples.append(sample)
        self._num_labels[sample.split] += len(labels)
        return sample

    def add(
        self, sample_id, split, tree, source, rgb, depth_m, K, cam_from_world, labels, origin=""
    ) -> Sample:
        """Encodes and adds one sample.

        Args:
          sample_id: str, unique. split: str. tree: int, in `trees[split]`.
          source: 'original' | 'rendered' (a 'mixed' dataset takes both, the others their own).
          rgb: [H, W, 3] uint8. depth_m: [H, W] metres, 0 (or non-finite) = no depth; stored as
            uint16 millimetres, clipped to 65.535 m. K: [3, 3]. cam_from_world: [4, 4].
          labels: ALL instances of the image (none filtered by occlusion).
        Returns: the `Sample` written.
        """
        tmp = self._begin(sample_id, split, tree, source)
        rgb, depth_m = np.asarray(rgb), np.asarray(depth_m, np.float64)
        where = f"{self.path}: sample {sample_id!r}"
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"{where}: rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
        if depth_m.shape != rgb.shape[:2]:
            raise ValueError(f"{where}: depth shape {depth_m.shape} != image shape {rgb.shape[:2]}")
        depth_m = np.where(np.isfinite(depth_m), depth_m, 0.0)
        if depth_m.min(initial=0.0) < 0:
            raise ValueError(f"{where}: negative depth {depth_m.min()}")
        depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
        h, w = rgb.shape[:2]
        sample = Sample.new(sample_id, split, tree, source, K, cam_from_world, w, h, origin)
        if not cv2.imwrite(str(tmp / sample.image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise ValueError(f"{where}: cv2.imwrite failed for {tmp / sample.image}")
        if not cv2.imwrite(str(tmp / sample.depth), depth_mm):
            raise ValueError(f"{where}: cv2.imwrite failed for {tmp / sample.depth}")
        return self._finish(sample, labels)

    def add_files(
        self, sample_id, split, tree, source, image, depth, K, cam_from_world, labels, origin=""
    ) -> Sample:
        """Adds a sample whose PNGs exist already (an 8-bit image, a 16-bit grey depth in mm):
        hard-linked where possible, else copied; never decoded. Width and height come from the
        PNG headers, which must agree."""
        tmp = self._begin(sample_id, split, tree, source)
        image_file, depth_file = pathlib.Path(image), pathlib.Path(depth)
        w, h, bits, _ = _png_header(image_file)
        dw, dh, dbits, dcolour = _png_header(depth_file)
        if bits != 8:
            raise ValueError(f"{image_file}: expected an 8-bit image, got {bits}-bit")
        if dbits != 16 or dcolour != 0:
            raise ValueError(f"{depth_file}: expected a 16-bit grey PNG (depth in mm)")
        if (dw, dh) != (w, h):
            raise ValueError(f"{depth_file}: size {dw}x{dh} != image {image_file} size {w}x{h}")
        sample = Sample.new(sample_id, split, tree, source, K, cam_from_world, w, h, origin)
        _link_or_copy(image_file, tmp / sample.image)
        _link_or_copy(depth_file, tmp / sample.depth)
        return self._finish(sample, labels)

    def add_from(self, dataset: Dataset, sample: Sample, sample_id: str | None = None) -> Sample:
        """Adds `sample` of another dataset (files linked, all labels, same split/tree/source)."""
        files = (dataset.path / sample.image, dataset.path / sample.depth)
        ids = (sample_id or sample.id, sample.split, sample.tree, sample.source)
        pose = (sample.K, sample.cam_from_world, dataset.labels(sample), sample.origin)
        return self.add_files(*ids, *files, *pose)


class Dataset:
    """A dataset folder opened by `read_dataset`: the one reader (the network reads through it).

    Attributes:
      path: the folder. info: dataset.json as a dict. samples: every `Sample`, file order.
    Methods: split(name), sample(id), labels(sample, max_occlusion=None), occlusion(sample),
      image(sample), depth(sample), num_labels(split, max_occlusion=None); len() = samples.
    """

    def __init__(self, path: pathlib.Path, info: dict, samples: list[Sample]):
        self.path, self.info, self.samples = path, info, samples
        self._by_id = {s.id: s for s in samples}
        self._occlusion: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def sample(self, sample_id: str) -> Sample:
        if sample_id not in self._by_id:
            raise ValueError(f"{self.path}: no sample {sample_id!r}")
        return self._by_id[sample_id]

    def split(self, name: str) -> list[Sample]:
        """The samples of split `name`, file order."""
        if name not in self.info["splits"]:
            raise ValueError(f"{self.path}: no split {name!r}, splits are {self.info['splits']}")
        return [s for s in self.samples if s.split == name]

    def labels(self, sample: Sample, max_occlusion: float | None = None) -> Labels:
        """The labels of `sample`: all instances, or those with occlusion <= max_occlusion."""
        path = self.path / sample.labels_file
        try:
            rows = json.loads(path.read_text())
            labels = Labels.from_json(rows)
        except FileNotFoundError as e:
            raise ValueError(f"{path}: missing labels file") from e
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: bad labels file ({type(e).__name__}: {e})") from e
        if np.isnan(labels.truncation).any():  # written before the field existed
            labels.truncation = truncation(labels, sample)
        _check_labels(labels, str(path))
        self._occlusion[sample.id] = np.asarray(labels.occlusion)
        return filter_occlusion(labels, max_occlusion)

    def occlusion(self, sample: Sample) -> np.ndarray:
        """[L] occlusion of all instances of `sample` (cached; for counting)."""
        if sample.id not in self._occlusion:
            self.labels(sample)
        return self._occlusion[sample.id]

    def image(self, sample: Sample) -> np.ndarray:
        """[H, W, 3] uint8 RGB."""
        path = self.path / sample.image
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{path}: missing or unreadable image")
        if bgr.shape[:2] != (sample.height, sample.width):
            raise ValueError(
                f"{path}: size {bgr.shape[1]}x{bgr.shape[0]} != samples.jsonl "
                f"{sample.width}x{sample.height}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def depth(self, sample: Sample) -> np.ndarray:
        """[H, W] float32 metres, 0 = no depth."""
        path = self.path / sample.depth
        mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mm is None:
            raise ValueError(f"{path}: missing or unreadable depth image")
        if mm.dtype != np.uint16 or mm.shape != (sample.height, sample.width):
            raise ValueError(
                f"{path}: expected uint16 {sample.height}x{sample.width}, got {mm.dtype} {mm.shape}"
            )
        return mm.astype(np.float32) / np.float32(1000.0)

    def num_labels(self, split: str, max_occlusion: float | None = None) -> int:
        """Instances in `split` with occlusion <= max_occlusion (None: all)."""
        limit = np.inf if max_occlusion is None else max_occlusion
        return int(sum(np.count_nonzero(self.occlusion(s) <= limit) for s in self.split(split)))


def _parse_sample(line: str, where: str, splits) -> Sample:
    try:
        d = json.loads(line)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from e
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object")
    missing = [k for k in SAMPLE_FIELDS if k not in d]
    if missing:
        raise ValueError(f"{where}: missing field(s) {missing}")
    if d["split"] not in splits:
        raise ValueError(f"{where}: split {d['split']!r} not in dataset.json splits {splits}")
    d["K"] = _intrinsics(d["K"], where + " K")
    d["cam_from_world"] = _matrix(d["cam_from_world"], (4, 4), where + " cam_from_world")
    d.update(id=str(d["id"]), tree=int(d["tree"]), width=int(d["width"]), height=int(d["height"]))
    return Sample(**{k: d[k] for k in SAMPLE_FIELDS}, origin=str(d.get("origin", "")))


def read_dataset(path) -> Dataset:
    """Opens a dataset folder. Checks dataset.json, every line of samples.jsonl and that every
    sample's image, depth and labels files exist; each error names the file (and line)."""
    path = pathlib.Path(path)
    info_file = path / "dataset.json"
    if not info_file.is_file():
        raise ValueError(f"{info_file}: missing (not a dataset folder)")
    try:
        info = json.loads(info_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{info_file}: not valid JSON ({e})") from e
    missing = [k for k in ("name", "source", "splits", "trees") if k not in info]
    if missing:
        raise ValueError(f"{info_file}: missing field(s) {missing}")
    samples_file = path / "samples.jsonl"
    if not samples_file.is_file():
        raise ValueError(f"{samples_file}: missing")
    samples, ids = [], set()
    for i, line in enumerate(samples_file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        s = _parse_sample(line, f"{samples_file}:{i}", info["splits"])
        if s.id in ids:
            raise ValueError(f"{samples_file}:{i}: duplicate sample id {s.id!r}")
        for rel in (s.image, s.depth, s.labels_file):
            if not (path / rel).is_file():
                raise ValueError(f"{path / rel}: missing (sample {s.id!r}, {samples_file}:{i})")
        ids.add(s.id)
        samples.append(s)
    return Dataset(path, info, samples)
