"""JAX's persistent compilation cache for the binaries: each XLA program compiled once.

A sweep trains several models of the same shapes in one process, each through freshly jitted
closures (new Python functions, the same XLA programs), and a rerun on the same workdir builds
the same programs again: with the cache on disk they compile once (the `:smoke` occlusion sweep's
second training stage 54 -> 11 s, the smoke dataset-size sweep 170 -> 73 s on the 2-core CPU).
JAX keys each entry by the program, the compile options, the devices and its own version, so an
entry is never reused for anything else.

A binary that imports this module gets `--compilation_cache`: a folder, '' for the default
(JAX_COMPILATION_CACHE_DIR when set, else WORKDIR/jax_cache), or 'off'.
"""

from __future__ import annotations

import os

import jax
from absl import flags, logging

_CACHE = flags.DEFINE_string(
    "compilation_cache",
    "",
    "folder of JAX's persistent compilation cache ('' = $JAX_COMPILATION_CACHE_DIR or "
    "WORKDIR/jax_cache; 'off' = none)",
)


def enable(workdir: str) -> str | None:
    """Points JAX's persistent compilation cache at the folder the flag names (see the module
    docstring) and returns it, or None when the flag is 'off'. JAX creates the folder at its
    first entry."""
    value = _CACHE.value
    if value == "off":
        return None
    path = value or jax.config.jax_compilation_cache_dir or os.path.join(workdir, "jax_cache")
    jax.config.update("jax_compilation_cache_dir", path)
    logging.info("persistent compilation cache: %s", path)
    return path
