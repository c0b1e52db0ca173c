"""Scripts that print speed and quality figures; not part of the test run."""

from __future__ import annotations

import ast


def parse_sets(items: list[str]) -> dict:
    """`--set` arguments ("a.b=value") -> {"a.b": value}, for
    `ConfigDict.update_from_flattened_dict`; a value that is not a Python literal stays text."""
    out = {}
    for item in items:
        key, _, text = item.partition("=")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out
