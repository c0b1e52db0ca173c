"""Cached pipeline stages: each stage's output lives under a key derived from its config.

A stage named `name` with config `c` and parent stages `p1, p2...` writes into
`WORKDIR/<name>-<key>/`, where `key` hashes `c` together with the parents' keys, so a changed
config rebuilds that stage and every stage after it, and an unchanged one is reused. While a stage
runs, its files live in `WORKDIR/<name>-<key>.partial/` (kept across interruptions, so stages that
checkpoint can resume); only a finished stage is renamed to its final name, with a `STAGE.json`
inside recording its config, parents and duration. Nothing half made ever carries the final name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import time
from collections.abc import Callable

from absl import logging

from gsplat_jax.io import atomic

MARKER = "STAGE.json"


def _plain(config):
    return config.to_dict() if hasattr(config, "to_dict") else config


def stage_key(name: str, config, parents: tuple[Stage, ...] = ()) -> str:
    """Key of a stage: sha256 of its name, config and its parents' keys (16 hex digits)."""
    text = json.dumps(
        dict(name=name, config=_plain(config), parents=[p.key for p in parents]),
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Stage:
    """A finished (or about to run) stage: its name, key and output folder."""

    name: str
    key: str
    path: pathlib.Path

    @property
    def info(self) -> dict:
        """The STAGE.json of a finished stage."""
        path = self.path / MARKER
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e}); delete its stage folder to rebuild") from e


def is_finished(path: pathlib.Path) -> bool:
    return (path / MARKER).is_file()


def run_stage(
    workdir,
    name: str,
    config,
    build: Callable[[pathlib.Path], dict | None],
    parents: tuple[Stage, ...] = (),
) -> Stage:
    """Runs `build(partial_dir)` unless a finished stage of this key exists; returns the Stage.

    `build` writes everything into the folder it is given (which may hold the files of an
    interrupted earlier attempt) and may return a small JSON-able summary that goes into
    STAGE.json. Finished stages of the same name under other keys are left in place (another
    config may want them back); see `stale_stages` to list them.
    """
    workdir = pathlib.Path(workdir).absolute()
    key = stage_key(name, config, parents)
    final = workdir / f"{name}-{key}"
    stage = Stage(name, key, final)
    if is_finished(final):
        logging.info("stage %s: reusing %s", name, final.name)
        return stage
    partial = workdir / f"{name}-{key}.partial"
    partial.mkdir(parents=True, exist_ok=True)
    logging.info("stage %s: building %s", name, final.name)
    start = time.time()
    summary = build(partial)
    seconds = time.time() - start
    doc = dict(
        name=name,
        key=key,
        config=_plain(config),
        parents={p.name: p.key for p in parents},
        seconds=round(seconds, 2),
        summary=summary or {},
    )
    atomic.write_json(partial / MARKER, doc, indent=1, sort_keys=True, default=list)
    try:
        os.rename(partial, final)  # fails if `final` exists (not empty)
    except OSError:
        if is_finished(final):  # another job finished the same stage meanwhile: keep it
            shutil.rmtree(partial, ignore_errors=True)
        else:  # a final folder without MARKER: replaced
            atomic.replace_folder(partial, final)
    logging.info("stage %s: done in %.1f s", name, seconds)
    return stage


def stale_stages(workdir, name: str, keep: Stage) -> list[pathlib.Path]:
    """Finished folders of stage `name` other than `keep` (outputs of other configs)."""
    workdir = pathlib.Path(workdir)
    return sorted(p for p in workdir.glob(f"{name}-*") if p != keep.path and is_finished(p))
