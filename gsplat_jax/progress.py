"""A small text progress bar and a JSON-lines metrics writer, shared by the trainers."""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np

from gsplat_jax.io import atomic


class ProgressBar:
    """`[#####.....] 120/1000 key=value ... s/step` on stderr, redrawn at most 4x a second;
    silent when not `enabled` (the other processes of a multi-host run)."""

    def __init__(self, total: int, start: int = 0, width: int = 30, stream=None, enabled=True):
        self.total, self.step, self.width, self.enabled = total, start, width, enabled
        self.stream = sys.stderr if stream is None else stream
        self._t0, self._s0, self._last = time.perf_counter(), start, 0.0

    def seconds_per_step(self) -> float:
        done = self.step - self._s0
        return (time.perf_counter() - self._t0) / done if done else math.nan

    def update(self, step: int, **values) -> None:
        self.step = step
        now = time.perf_counter()
        if not self.enabled or (now - self._last < 0.25 and step < self.total):
            return
        self._last = now
        filled = int(self.width * step / max(self.total, 1))
        items = " ".join(f"{k}={_fmt(v)}" for k, v in values.items())
        bar = "#" * filled + "." * (self.width - filled)
        line = f"\r[{bar}] {step}/{self.total} {items} {self.seconds_per_step():.3f}s/step"
        self.stream.write(line)
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        self.stream.write("\n")
        self.stream.flush()


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


class MetricsWriter:
    """Appends one JSON object per line to `path` (flushed each time, so a crash keeps it);
    writes nothing when not `enabled` (the other processes of a multi-host run)."""

    def __init__(self, path: str, enabled: bool = True):
        if enabled:
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        self.path, self.enabled = path, enabled

    def truncate_after(self, step: int) -> list[dict]:
        """Drops rows past `step` (written by a run that died before its next checkpoint) and
        returns the rows kept, parsed ([] when not enabled or there is no file yet)."""
        if not self.enabled or not os.path.exists(self.path):
            return []
        with open(self.path) as f:
            lines = f.readlines()
        kept, rows = [], []
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                row_step = row["step"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                if i == len(lines) - 1 and not line.endswith("\n"):
                    break  # torn by a run killed while writing it
                raise ValueError(f"{self.path}: line {i + 1} is no metrics row ({e!r})") from e
            if row_step <= step:
                kept.append(line if line.endswith("\n") else line + "\n")
                rows.append(row)
        atomic.write_text(self.path, "".join(kept))
        return rows

    def write(self, step: int, **metrics) -> None:
        if not self.enabled:
            return
        row = {"step": int(step), **{k: _jsonable(v) for k, v in metrics.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")


def _jsonable(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


def to_jsonable(obj):
    """JSON-ready copy of nested dicts / lists / tuples: numpy and jax arrays and scalars become
    Python numbers and lists, dict keys strings."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "__array__"):
        return np.asarray(obj).tolist()
    return obj
