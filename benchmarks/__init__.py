"""Scripts that print speed and quality figures; not part of the test run."""

from __future__ import annotations

import ast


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
