"""Tests for gsplat_jax.io.ply: Inria Gaussian PLY and coloured point-cloud PLY."""

import os

import numpy as np
import pytest

from gsplat_jax.gaussians import Gaussians, from_activated
from gsplat_jax.io import ply

_CODES = {"float": "f4", "double": "f8", "uchar": "u1", "short": "i2", "int": "i4"}
_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">"}


def _inria_names(num_rest):
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(num_rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def _columns(rng, v, num_rest):
    """Random float32-representable values for every Inria property: name -> [v]."""
    return {
        n: rng.normal(size=v).astype(np.float32).astype(np.float64) for n in _inria_names(num_rest)
    }


def _write_file(path, fmt, props, cols, faces=(), faces_first=False):
    """Hand-writes a PLY file. props: [(type, name)]; cols: name -> [V]; faces: index triples."""
    v = len(next(iter(cols.values())))
    vert_header = [f"element vertex {v}"] + [f"property {t} {n}" for t, n in props]
    face_header = [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    if fmt == "ascii":
        fmt_value = {"u1": lambda x: str(int(x)), "i2": lambda x: str(int(x))}
        rows = [
            " ".join(
                fmt_value.get(_CODES[t], lambda x: repr(float(x)))(cols[n][i]) for t, n in props
            )
            for i in range(v)
        ]
        vert_body = "".join(r + "\n" for r in rows).encode()
        face_body = "".join(f"3 {a} {b} {c}\n" for a, b, c in faces).encode()
    else:
        e = _ENDIAN[fmt]
        data = np.empty(v, [(n, e + _CODES[t]) for t, n in props])
        for _, n in props:
            data[n] = cols[n]
        vert_body = data.tobytes()
        face_body = b"".join(b"\x03" + np.asarray(f, e + "i4").tobytes() for f in faces)
    elements = [(face_header, face_body), (vert_header, vert_body)]
    if not faces_first:
        elements.reverse()
    header = ["ply", f"format {fmt} 1.0", "comment hand-written"]
    header += elements[0][0] + (elements[1][0] if faces else []) + ["end_header"]
    body = elements[0][1] + (elements[1][1] if faces else b"")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode() + body)


def _expected_sh(cols, num_rest):
    """[V, K, 3] from columns: DC from f_dc_c; rest coefficient j of channel c is
    f_rest_{c * (K - 1) + j} (channel-major)."""
    k1 = num_rest // 3
    v = len(cols["x"])
    sh = np.zeros((v, k1 + 1, 3), np.float32)
    for c in range(3):
        sh[:, 0, c] = cols[f"f_dc_{c}"]
        for j in range(k1):
            sh[:, 1 + j, c] = cols[f"f_rest_{c * k1 + j}"]
    return sh


def _assert_matches_columns(g, cols, num_rest):
    def stack(*names):
        return np.stack([cols[n] for n in names], axis=1).astype(np.float32)

    np.testing.assert_array_equal(g.means, stack("x", "y", "z"))
    np.testing.assert_array_equal(g.quats, stack("rot_0", "rot_1", "rot_2", "rot_3"))
    np.testing.assert_array_equal(g.log_scales, stack("scale_0", "scale_1", "scale_2"))
    np.testing.assert_array_equal(g.opacity_logits, cols["opacity"].astype(np.float32))
    np.testing.assert_array_equal(g.sh, _expected_sh(cols, num_rest))
    assert np.asarray(g.alive).all()


def _random_gaussians(n, degree, seed=0):
    rng = np.random.default_rng(seed)
    return from_activated(
        means=rng.normal(size=(n, 3)),
        quats=rng.normal(size=(n, 4)),
        scales=np.exp(rng.normal(size=(n, 3))),
        opacities=rng.uniform(0.05, 0.95, size=n),
        sh=rng.normal(size=(n, (degree + 1) ** 2, 3)),
        alive=np.arange(n) % 3 != 1,
    )


def _raw_fields(g: Gaussians, mask=None):
    fields = (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)
    return [np.asarray(a) if mask is None else np.asarray(a)[mask] for a in fields]


@pytest.mark.parametrize("degree", [0, 3])
def test_round_trip_alive_only_and_capacity(tmp_path, degree):
    g = _random_gaussians(10, degree)
    alive = np.asarray(g.alive)
    path = tmp_path / "splat.ply"
    ply.write_ply(path, g)
    back = ply.read_ply(path)
    assert back.capacity == alive.sum() and back.sh_degree == degree
    assert np.asarray(back.alive).all()
    for a, b in zip(_raw_fields(back), _raw_fields(g, alive), strict=True):
        np.testing.assert_array_equal(a, b)

    padded = ply.read_ply(path, capacity=16)
    n = int(alive.sum())
    assert padded.capacity == 16 and padded.sh.shape == (16, (degree + 1) ** 2, 3)
    np.testing.assert_array_equal(padded.alive, np.arange(16) < n)
    for a, b in zip(_raw_fields(padded, np.arange(16) < n), _raw_fields(g, alive), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.isfinite(np.concatenate([a.reshape(16, -1) for a in _raw_fields(padded)], 1)).all()
    np.testing.assert_array_equal(padded.opacities[n:], 0.0)


def test_write_all_slots(tmp_path):
    g = _random_gaussians(7, 1)
    ply.write_ply(tmp_path / "all.ply", g, only_alive=False)
    back = ply.read_ply(tmp_path / "all.ply")
    assert back.capacity == 7 and np.asarray(back.alive).all()
    for a, b in zip(_raw_fields(back), _raw_fields(g), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("faces_first", [False, True])
def test_extra_properties_elements_types_and_order(tmp_path, faces_first):
    rng = np.random.default_rng(1)
    cols = _columns(rng, 5, 9)
    cols["scale_1"] = np.array([-3, -2, -4, -1, -5], np.float64)  # stored as short
    cols["red"] = np.array([0, 255, 7, 8, 9], np.float64)
    cols["custom"] = rng.normal(size=5)
    types = {"x": "double", "rot_2": "double", "scale_1": "short", "red": "uchar"}
    names = list(rng.permutation(_inria_names(9)))
    names.insert(4, "red")
    names.insert(11, "custom")
    props = [(types.get(n, "float"), n) for n in names]
    path = tmp_path / "other_tool.ply"
    faces = [(0, 1, 2), (2, 3, 4)]
    _write_file(path, "binary_little_endian", props, cols, faces=faces, faces_first=faces_first)
    g = ply.read_ply(path)
    assert g.capacity == 5 and g.sh_degree == 1
    _assert_matches_columns(g, cols, 9)


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian"])
def test_ascii_and_big_endian(tmp_path, fmt):
    cols = _columns(np.random.default_rng(2), 4, 24)
    names = _inria_names(24)[::-1]
    props = [("double" if n.startswith("f_rest") else "float", n) for n in names]
    path = tmp_path / f"{fmt}.ply"
    _write_file(path, fmt, props, cols, faces=[(0, 1, 2)], faces_first=True)
    g = ply.read_ply(path)
    assert g.sh_degree == 2
    _assert_matches_columns(g, cols, 24)


@pytest.mark.parametrize("num_rest, degree", [(0, 0), (45, 3)])
def test_other_writers_files_at_degrees_0_and_3(tmp_path, num_rest, degree):
    """Files our writer did not make (shuffled properties, an extra one, double f_rest) at the
    lowest and highest SH degree."""
    rng = np.random.default_rng(3 + degree)
    cols = _columns(rng, 6, num_rest)
    cols["confidence"] = rng.uniform(size=6)
    names = list(rng.permutation(_inria_names(num_rest) + ["confidence"]))
    props = [("double" if n.startswith("f_rest") else "float", n) for n in names]
    path = tmp_path / f"degree{degree}.ply"
    _write_file(path, "binary_little_endian", props, cols)
    g = ply.read_ply(path)
    assert g.capacity == 6 and g.sh_degree == degree
    _assert_matches_columns(g, cols, num_rest)


def test_f_rest_is_channel_major_on_read_and_write(tmp_path):
    cols = {n: np.zeros(1) for n in _inria_names(9)}
    for c in range(3):
        cols[f"f_dc_{c}"][0] = c + 1.0
    for i in range(9):
        cols[f"f_rest_{i}"][0] = 10.0 + i
    path = tmp_path / "hand.ply"
    _write_file(path, "binary_little_endian", [("float", n) for n in _inria_names(9)], cols)
    # Rows are SH bases, columns r g b: red rest = f_rest_0..2, green 3..5, blue 6..8.
    expected = np.array([[1, 2, 3], [10, 13, 16], [11, 14, 17], [12, 15, 18]], np.float32)
    g = ply.read_ply(path)
    np.testing.assert_array_equal(g.sh[0], expected)

    out = tmp_path / "out.ply"
    g = from_activated(np.zeros((1, 3)), [[1, 0, 0, 0]], np.ones((1, 3)), [0.5], expected[None])
    ply.write_ply(out, g)
    raw = out.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    names = [line.split()[2] for line in lines if line.startswith("property float")]
    assert names == _inria_names(9)
    values = dict(zip(names, np.frombuffer(body, "<f4"), strict=True))
    assert [values[f"f_rest_{i}"] for i in range(9)] == list(range(10, 19))
    assert [values[n] for n in ("nx", "ny", "nz")] == [0, 0, 0]


def _assert_ply_error(path, *fragments):
    with pytest.raises(ply.PlyError) as info:
        ply.read_ply(path)
    assert isinstance(info.value, ValueError)
    msg = str(info.value)
    assert str(path) in msg
    for fragment in fragments:
        assert fragment in msg, msg


def test_truncated(tmp_path):
    path = tmp_path / "short.ply"
    ply.write_ply(path, _random_gaussians(6, 1))
    path.write_bytes(path.read_bytes()[:-5])
    _assert_ply_error(path, "truncated")


def test_truncated_ascii(tmp_path):
    path = tmp_path / "short.ply"
    cols = _columns(np.random.default_rng(3), 3, 0)
    _write_file(path, "ascii", [("float", n) for n in _inria_names(0)], cols)
    path.write_bytes(path.read_bytes().replace(b"element vertex 3", b"element vertex 4"))
    _assert_ply_error(path, "truncated")


def test_missing_properties_are_named(tmp_path):
    path = tmp_path / "missing.ply"
    cols = _columns(np.random.default_rng(4), 3, 0)
    props = [("float", n) for n in _inria_names(0) if n not in ("opacity", "rot_2")]
    _write_file(path, "binary_little_endian", props, cols)
    _assert_ply_error(path, "opacity", "rot_2")


def test_non_finite_names_property_and_rows(tmp_path):
    path = tmp_path / "nan.ply"
    cols = _columns(np.random.default_rng(5), 4, 0)
    cols["opacity"][[0, 2]] = np.nan
    cols["scale_1"][3] = np.inf
    _write_file(path, "binary_little_endian", [("float", n) for n in _inria_names(0)], cols)
    _assert_ply_error(path, "non-finite", "'opacity': 2", "'scale_1': 1")


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"not a ply file\n",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n",
        b"ply\nformat weird 1.0\nelement vertex 0\nend_header\n",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n0\n",
        b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
        b"ply\nelement vertex 0\nend_header\n",
    ],
)
def test_bad_header(tmp_path, content):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    _assert_ply_error(path)


def test_no_vertex_element(tmp_path):
    path = tmp_path / "faces.ply"
    path.write_bytes(
        b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int i\nend_header\n"
    )
    _assert_ply_error(path, "vertex")


def test_bad_f_rest_count(tmp_path):
    path = tmp_path / "rest.ply"
    cols = _columns(np.random.default_rng(6), 2, 5)
    _write_file(path, "binary_little_endian", [("float", n) for n in _inria_names(5)], cols)
    _assert_ply_error(path, "5 f_rest")


def test_capacity_too_small(tmp_path):
    path = tmp_path / "splat.ply"
    ply.write_ply(path, _random_gaussians(6, 0))
    with pytest.raises(ply.PlyError, match="capacity"):
        ply.read_ply(path, capacity=2)


def test_atomic_write_leaves_no_temp_files(tmp_path, monkeypatch):
    path = tmp_path / "splat.ply"
    ply.write_ply(path, _random_gaussians(5, 1, seed=1))
    ply.write_ply(path, _random_gaussians(5, 1, seed=2))  # overwrite in place
    assert os.listdir(tmp_path) == ["splat.ply"]
    before = path.read_bytes()

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(ply.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        ply.write_ply(path, _random_gaussians(5, 1, seed=3))
    with pytest.raises(OSError, match="disk full"):
        ply.write_points_ply(tmp_path / "pts.ply", np.zeros((2, 3)), np.zeros((2, 3)))
    assert os.listdir(tmp_path) == ["splat.ply"]
    assert path.read_bytes() == before


def test_points_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    points = rng.normal(size=(20, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(20, 3)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    ply.write_points_ply(path, points, colors)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    for channel in ("red", "green", "blue"):
        assert f"property uchar {channel}" in header
    p, c = ply.read_points_ply(path)
    np.testing.assert_array_equal(p, points)
    np.testing.assert_array_equal(c, colors)
    assert c.dtype == np.uint8

    ply.write_points_ply(path, points, colors / 255.0)  # floats in [0, 1]
    np.testing.assert_array_equal(ply.read_points_ply(path)[1], colors)
    assert os.listdir(tmp_path) == ["cloud.ply"]


def test_points_missing_colours(tmp_path):
    path = tmp_path / "xyz.ply"
    _write_file(path, "ascii", [("float", n) for n in "xyz"], {n: np.zeros(2) for n in "xyz"})
    with pytest.raises(ply.PlyError, match="red"):
        ply.read_points_ply(path)
