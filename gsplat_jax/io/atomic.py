"""Atomic writes: a file or folder appears whole at its path, or the path keeps what it held.

A file is written to a hidden temporary beside its target (the same folder, so that the rename
is atomic) and renamed over it; on any error the temporary is removed. A folder is built under
a temporary name by its caller and swapped in by `replace_folder`.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import uuid


@contextlib.contextmanager
def writing(path, suffix: str = ""):
    """`with writing(path) as tmp:` write the file at `tmp` (a pathlib.Path); on a clean exit it
    is renamed over `path`, on an exception removed. `suffix` ends the temporary's name, for
    writers that pick the format from it (cv2.imwrite, matplotlib's savefig)."""
    path = pathlib.Path(path)
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp{suffix}"
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path, data: bytes) -> None:
    with writing(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str) -> None:
    with writing(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, **dumps_kwargs) -> None:
    """json.dumps(obj, **dumps_kwargs) plus a newline, atomically (the text is made before any
    file is opened, so an object that does not serialise leaves nothing behind)."""
    write_text(path, json.dumps(obj, **dumps_kwargs) + "\n")


def replace_folder(tmp, target) -> None:
    """Renames the finished folder `tmp` to `target`. An existing `target` is first moved aside
    (to `.NAME.old-PID` beside it) and deleted afterwards, or moved back if the rename fails."""
    tmp, target = pathlib.Path(tmp), pathlib.Path(target)
    if not target.exists():
        os.rename(tmp, target)
        return
    old = target.parent / f".{target.name}.old-{os.getpid()}"
    if old.exists():
        shutil.rmtree(old)
    os.rename(target, old)
    try:
        os.rename(tmp, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
