"""Scripts that print speed and quality figures; not part of the test run."""

from __future__ import annotations

import ast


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
