"""Tests of gsplat_jax.progress: the metrics file's resume truncation and JSON conversion."""

import json

import numpy as np
import pytest

from gsplat_jax import progress


def _rows(path):
    return [json.loads(line)["step"] for line in path.read_text().splitlines()]


def test_truncate_after_drops_later_rows_and_a_torn_last_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    w = progress.MetricsWriter(str(path))
    for step in (1, 2, 3, 4):
        w.write(step, loss=np.float32(0.5))
    with open(path, "a") as f:
        f.write('{"step": 5, "lo')  # the run was killed while writing this row
    kept = w.truncate_after(3)
    assert _rows(path) == [1, 2, 3]
    assert kept == [{"step": s, "loss": 0.5} for s in (1, 2, 3)]
    w.write(4, loss=1.0)
    assert _rows(path) == [1, 2, 3, 4]
    assert json.loads(path.read_text().splitlines()[0]) == {"step": 1, "loss": 0.5}


def test_truncate_after_keeps_a_complete_last_row_without_newline(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\n{"step": 2}')
    assert progress.MetricsWriter(str(path)).truncate_after(5) == [{"step": 1}, {"step": 2}]
    progress.MetricsWriter(str(path)).write(3)
    assert _rows(path) == [1, 2, 3]


def test_truncate_after_names_the_file_and_line_of_a_bad_row(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2 is no metrics row"):
        progress.MetricsWriter(str(path)).truncate_after(5)
    path.write_text('{"step": 1}\n{"loss": 2}\n')
    with pytest.raises(ValueError, match=r"line 2"):
        progress.MetricsWriter(str(path)).truncate_after(5)
    assert path.read_text() == '{"step": 1}\n{"loss": 2}\n'  # left as it was


def test_to_jsonable_turns_arrays_and_keys_into_json():
    obj = {1: np.arange(2), "b": (np.float32(0.5), [np.int64(3)])}
    assert json.loads(json.dumps(progress.to_jsonable(obj))) == {"1": [0, 1], "b": [0.5, [3]]}


def test_truncate_after_without_a_file_or_disabled_keeps_nothing(tmp_path):
    path = tmp_path / "metrics.jsonl"
    assert progress.MetricsWriter(str(path)).truncate_after(3) == []
    path.write_text('{"step": 1}\n')
    assert progress.MetricsWriter(str(path), enabled=False).truncate_after(3) == []
    assert path.read_text() == '{"step": 1}\n'
