"""Inria-format 3D Gaussian Splatting PLY files, and plain coloured point clouds.

The Inria layout is one `vertex` element with float properties
`x y z nx ny nz f_dc_0..2 f_rest_0..M-1 opacity scale_0..2 rot_0..3`, holding raw parameters:
log-scales, logit-opacities and the wxyz quaternion (rot_0 = w). f_rest is channel-major: all
red higher-order coefficients, then green, then blue, so M = 3 (K - 1) for K SH bases.

The reader is a small numpy PLY parser (ascii, binary_little_endian and binary_big_endian; any
scalar property type; extra properties and elements ignored); the writers write
binary_little_endian float32 atomically (`gsplat_jax.io.atomic`).
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from gsplat_jax.gaussians import Gaussians, pad
from gsplat_jax.io import atomic

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": "<", "binary_little_endian": "<", "binary_big_endian": ">"}
_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest_* properties -> SH degree


class PlyError(ValueError):
    """A PLY file that cannot be read; the message names the file and the problem."""


def _gaussian_names(num_rest: int) -> list[str]:
    """Property names of the Inria layout, in the order the Inria writer uses."""
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(num_rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def _parse_header(path: str, f) -> tuple[str, list[tuple[str, int, list]]]:
    """Reads the header from the open binary file `f`, leaving it at the first data byte.

    Returns:
      (format, elements), each element (name, count, properties) with properties a list of
      (name, numpy type code) or (name, (count type code, item type code)) for list properties.
    """
    if f.readline(16).rstrip(b"\r\n") != b"ply":
        raise PlyError(f"{path}: not a PLY file (first line is not 'ply')")
    fmt, elements = None, []
    while True:
        raw = f.readline()
        if not raw:
            raise PlyError(f"{path}: bad PLY header: no 'end_header' line")
        try:
            words = raw.decode("ascii").split()
        except UnicodeDecodeError as e:
            raise PlyError(f"{path}: bad PLY header: non-ASCII header line {raw[:40]!r}") from e
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key, args = words[0], words[1:]
        if key == "end_header":
            break
        if key == "format" and len(args) == 2 and args[0] in _FORMATS:
            fmt = args[0]
        elif key == "element" and len(args) == 2 and args[1].isdigit():
            elements.append((args[0], int(args[1]), []))
        elif key == "property" and elements and len(args) == 2 and args[0] in _TYPES:
            elements[-1][2].append((args[1], _TYPES[args[0]]))
        elif (
            key == "property"
            and elements
            and len(args) == 4
            and args[0] == "list"
            and args[1] in _TYPES
            and args[2] in _TYPES
        ):
            elements[-1][2].append((args[3], (_TYPES[args[1]], _TYPES[args[2]])))
        else:
            raise PlyError(f"{path}: bad PLY header line {' '.join(words)!r}")
    if fmt is None:
        raise PlyError(f"{path}: bad PLY header: no valid 'format' line")
    return fmt, elements


def _skip_binary_element(path: str, body: bytes, offset: int, count: int, props, e: str) -> int:
    """Offset just past `count` binary rows of an element (rows with list properties vary)."""
    if all(isinstance(t, str) for _, t in props):
        return offset + count * np.dtype([(n, e + t) for n, t in props]).itemsize
    for _ in range(count):
        for _, t in props:
            if isinstance(t, str):
                offset += np.dtype(t).itemsize
                continue
            if offset + np.dtype(t[0]).itemsize > len(body):
                raise PlyError(f"{path}: truncated PLY data (file ends inside a list property)")
            n = int(np.frombuffer(body, e + t[0], 1, offset)[0])
            offset += np.dtype(t[0]).itemsize + n * np.dtype(t[1]).itemsize
    return offset


def _read_vertices(path) -> np.ndarray:
    """The `vertex` element of a PLY file as a structured array [V] (one field per property)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        fmt, elements = _parse_header(path, f)
        body = f.read()
    names = [el[0] for el in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: no 'vertex' element (elements: {names})")
    index = names.index("vertex")
    _, count, props = elements[index]
    prop_names = [n for n, _ in props]
    if any(not isinstance(t, str) for _, t in props):
        raise PlyError(f"{path}: list properties in the 'vertex' element are not supported")
    if len(set(prop_names)) != len(prop_names):
        raise PlyError(f"{path}: duplicate property names in the 'vertex' element")
    e = _FORMATS[fmt]
    dtype = np.dtype([(n, e + t) for n, t in props])
    if fmt == "ascii":
        lines = body.decode("ascii", errors="replace").splitlines()
        start = sum(el[1] for el in elements[:index])  # one row per line
        rows = lines[start : start + count]
        if len(rows) < count:
            raise PlyError(f"{path}: truncated PLY data: {len(rows)} of {count} vertex rows")
        try:
            values = np.array(" ".join(rows).split(), np.float64).reshape(count, len(props))
        except ValueError as err:
            raise PlyError(f"{path}: malformed ascii vertex rows ({err})") from err
        out = np.empty(count, dtype)
        for i, n in enumerate(prop_names):
            out[n] = values[:, i]
        return out
    offset = 0
    for _, n_rows, el_props in elements[:index]:
        offset = _skip_binary_element(path, body, offset, n_rows, el_props, e)
    if offset + count * dtype.itemsize > len(body):
        have = max(len(body) - offset, 0) // dtype.itemsize
        raise PlyError(f"{path}: truncated PLY data: {have} of {count} vertex rows present")
    return np.frombuffer(body, dtype, count, offset)


def _columns(path, vertices: np.ndarray, names: list[str]) -> np.ndarray:
    """[V, len(names)] float32 columns, checked to be present and finite."""
    missing = [n for n in names if n not in vertices.dtype.names]
    if missing:
        raise PlyError(f"{path}: missing required vertex properties {missing}")
    cols = np.stack([vertices[n].astype(np.float32) for n in names], axis=1)
    bad = ~np.isfinite(cols)
    if bad.any():
        counts = {n: int(c) for n, c in zip(names, bad.sum(axis=0), strict=True) if c}
        raise PlyError(f"{path}: non-finite values (property: rows) {counts}")
    return cols


def _atomic_write(path, header: list[str], data: np.ndarray) -> None:
    """Writes header lines + binary rows to a temporary file beside `path`, then renames it."""
    lines = ["ply", "format binary_little_endian 1.0", *header, "end_header"]
    with atomic.writing(path) as tmp, open(tmp, "xb") as f:
        f.write(("\n".join(lines) + "\n").encode("ascii"))
        f.write(data.tobytes())


def write_ply(path, gaussians: Gaussians, only_alive: bool = True) -> None:
    """Writes Gaussians as an Inria-format PLY (binary_little_endian, float32), atomically.

    Args:
      path: destination file.
      gaussians: [N] slots with sh [N, K, 3]; raw parameters are written unchanged.
      only_alive: skip dead slots (default); if False all N slots are written (and read back
        as alive).
    """
    means = np.asarray(gaussians.means, np.float32)
    sh = np.asarray(gaussians.sh, np.float32)
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(len(sh), -1)  # channel-major, [N, 3(K-1)]
    cols = np.concatenate(
        [
            means,
            np.zeros_like(means),  # nx ny nz
            sh[:, 0, :],
            rest,
            np.asarray(gaussians.opacity_logits, np.float32)[:, None],
            np.asarray(gaussians.log_scales, np.float32),
            np.asarray(gaussians.quats, np.float32),
        ],
        axis=1,
    )
    if only_alive:
        cols = cols[np.asarray(gaussians.alive, bool)]
    names = _gaussian_names(rest.shape[1])
    header = [f"element vertex {len(cols)}"] + [f"property float {name}" for name in names]
    _atomic_write(path, header, np.ascontiguousarray(cols, "<f4"))


def read_ply(path, capacity: int | None = None) -> Gaussians:
    """Reads an Inria-format Gaussian PLY written by any 3DGS tool.

    Args:
      path: a PLY file (ascii or binary, any scalar property types, extra properties and
        elements ignored, property order free).
      capacity: number of slots N >= V; slots past the V file rows are dead padding
        (default N = V).

    Returns:
      Gaussians with N slots, SH degree from the number of f_rest_* properties
      (0, 9, 24, 45 -> degree 0..3), sh [N, (degree+1)^2, 3].

    Raises:
      PlyError: unreadable header, no vertex element, missing properties, truncated data,
        non-finite values, an f_rest count that is no SH degree, or capacity < V.
    """
    vertices = _read_vertices(path)
    num_rest = sum(1 for n in vertices.dtype.names if n.startswith("f_rest_"))
    if num_rest not in _REST_COUNTS:
        raise PlyError(
            f"{os.fspath(path)}: {num_rest} f_rest_* properties; expected 0, 9, 24 or 45 "
            "(SH degree 0..3)"
        )
    names = [n for n in _gaussian_names(num_rest) if n not in ("nx", "ny", "nz")]
    cols = _columns(path, vertices, names)
    v = len(cols)
    n = v if capacity is None else capacity
    if n < v:
        raise PlyError(f"{os.fspath(path)}: {v} Gaussians do not fit capacity {n}")
    k = num_rest // 3 + 1
    rest = cols[:, 6 : 6 + num_rest].reshape(v, 3, k - 1).transpose(0, 2, 1)
    sh = np.concatenate([cols[:, None, 3:6], rest], axis=1)
    tail = cols[:, 6 + num_rest :]  # opacity, scale_0..2, rot_0..3
    gaussians = Gaussians(
        means=jnp.asarray(cols[:, 0:3]),
        quats=jnp.asarray(tail[:, 4:8]),
        log_scales=jnp.asarray(tail[:, 1:4]),
        opacity_logits=jnp.asarray(tail[:, 0]),
        sh=jnp.asarray(sh),
        alive=jnp.ones((v,), bool),
    )
    return pad(gaussians, n)


def write_points_ply(path, points: np.ndarray, colors: np.ndarray) -> None:
    """Writes a coloured point cloud (x y z float, red green blue uchar), atomically.

    Args:
      points: [P, 3] positions.
      colors: [P, 3] uint8, or floats in [0, 1] (scaled by 255, rounded, clipped).
    """
    points, colors = np.asarray(points), np.asarray(colors)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"points and colors must be [P, 3], got {points.shape}, {colors.shape}")
    if colors.dtype != np.uint8:
        colors = np.clip(np.round(colors.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    dtype = np.dtype([(n, "<f4") for n in "xyz"] + [(n, "u1") for n in ("red", "green", "blue")])
    data = np.empty(len(points), dtype)
    for i, n in enumerate("xyz"):
        data[n] = points[:, i]
    for i, n in enumerate(("red", "green", "blue")):
        data[n] = colors[:, i]
    header = [f"element vertex {len(points)}"] + [
        f"property {'float' if n in 'xyz' else 'uchar'} {n}" for n in dtype.names
    ]
    _atomic_write(path, header, data)


def read_points_ply(path) -> tuple[np.ndarray, np.ndarray]:
    """Reads a coloured point cloud PLY (any format; extra properties ignored).

    Returns:
      points: [P, 3] float32; colors: [P, 3] uint8 (float colours in the file are taken as
      [0, 1] and scaled by 255).
    """
    vertices = _read_vertices(path)
    points = _columns(path, vertices, ["x", "y", "z"])
    rgb = ["red", "green", "blue"]
    colors = _columns(path, vertices, rgb).astype(np.float64)
    if vertices.dtype["red"].kind == "f":
        colors = np.round(colors * 255.0)
    return points, np.clip(colors, 0, 255).astype(np.uint8)
