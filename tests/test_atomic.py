"""Tests of gsplat_jax.io.atomic: whole files and folders, or what was there before."""

import json
import os

import numpy as np
import pytest

from gsplat_jax.io import atomic


def test_write_replaces_whole_files_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    atomic.write_json(path, {"x": 1}, indent=1)
    atomic.write_json(path, {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]} and path.read_text().endswith("\n")
    atomic.write_bytes(tmp_path / "b.bin", b"\x00\x01")
    atomic.write_text(tmp_path / "c.txt", "hi")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01" and (
        tmp_path / "c.txt"
    ).read_text() == "hi"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.bin", "c.txt"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    with pytest.raises(TypeError):
        atomic.write_json(path, {"x": object()})  # does not serialise
    with pytest.raises(RuntimeError), atomic.writing(path, suffix=".png") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".png") and tmp.name.startswith(".")
        tmp.write_text("half")
        raise RuntimeError("writer died")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_replace_folder_swaps_in_and_puts_the_old_one_back_on_failure(tmp_path, monkeypatch):
    target, new = tmp_path / "data", tmp_path / ".data.tmp"
    new.mkdir()
    (new / "f").write_text("1")
    atomic.replace_folder(new, target)  # no target yet
    assert (target / "f").read_text() == "1" and not new.exists()
    new.mkdir()
    (new / "f").write_text("2")
    atomic.replace_folder(new, target)
    assert (target / "f").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # the old one is gone

    new.mkdir()
    (new / "f").write_text("3")
    real, calls = os.rename, []

    def failing(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new folder's rename into place
            raise OSError("disk gone")
        real(src, dst)

    monkeypatch.setattr(os, "rename", failing)
    with pytest.raises(OSError, match="disk gone"):
        atomic.replace_folder(new, target)
    monkeypatch.setattr(os, "rename", real)
    assert (target / "f").read_text() == "2" and (new / "f").read_text() == "3"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".data.tmp", "data"]


def test_ply_and_numpy_writers_go_through_it(tmp_path):
    """Writers that open the temporary themselves ('xb') work inside `writing`."""
    path = tmp_path / "ids.npy"
    with atomic.writing(path) as tmp, open(tmp, "xb") as f:
        np.save(f, np.arange(3))
    np.testing.assert_array_equal(np.load(path), [0, 1, 2])
