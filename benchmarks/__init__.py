"""Scripts that print speed and quality figures; not part of the test run."""

from __future__ import annotations

import ast
import json
import os

RUN_SETTINGS = "benchmark_settings.json"  # what benchmarks.freshnet trained a workdir with


def add_set_argument(parser, what: str = "config") -> None:
    """The scripts' repeatable `--set key=value ...` option (read with `parse_sets`)."""
    parser.add_argument("--set", nargs="*", action="extend", default=[],
                        help=f"{what} overrides: a.b=value (repeatable)")  # fmt: skip


def parse_sets(items: list[str]) -> dict:
    """`--set` arguments ("a.b=value") -> {"a.b": value}, for
    `ConfigDict.update_from_flattened_dict`; a value that is not a Python literal stays text."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: --set {item!r}: expected key=value, e.g. mcmc.grow_rate=0.2")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


def freshnet_config(settings: dict):
    """The training config of benchmarks.freshnet's `settings` (variant, max_steps,
    batch_size, set: [key=value])."""
    from configs import train_freshnet

    config = train_freshnet.get_config(settings["variant"])
    if settings.get("max_steps") is not None:
        config.max_steps = settings["max_steps"]
    if settings.get("batch_size") is not None:
        config.data.batch_size = settings["batch_size"]
    config.update_from_flattened_dict(parse_sets(settings.get("set", [])))
    return config


def save_settings(workdir: str, settings: dict) -> None:
    """Records `settings` in workdir/RUN_SETTINGS, or checks them against the recorded ones
    (a resumed run must train as it started)."""
    from gsplat_jax.io import atomic

    path = os.path.join(workdir, RUN_SETTINGS)
    old = load_settings(workdir)
    if old is not None and old != settings:
        raise SystemExit(f"{path}: the workdir was trained with {old}, this call asks for "
                         f"{settings}; use another --workdir")  # fmt: skip
    if old is None:
        os.makedirs(workdir, exist_ok=True)
        atomic.write_json(path, settings, indent=1, sort_keys=True)


def load_settings(workdir: str) -> dict | None:
    """workdir/RUN_SETTINGS, or None for a workdir without it."""
    path = os.path.join(workdir, RUN_SETTINGS)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path}: not JSON ({e})") from e
