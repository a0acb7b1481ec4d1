"""Spec strings ``name:key=value,key=value``: how the commands name agents and families.

Values are read as Python literals (numbers, booleans, strings in quotes, lists and tuples),
anything else as a plain string (a path); commas inside brackets belong to the value.
"""

from __future__ import annotations

import ast

from lftgym.errors import ConfigError


def parse_spec(spec: str, what: str) -> tuple[str, dict]:
    """``(name, settings)`` of ``spec``; ``what`` names the kind of thing in messages.

    Raises
    ------
    ConfigError
        For a spec that is not a string or an item that does not read ``key=value``.
    """
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"a {what} spec must be a non-empty string such as 'name' or "
                          f"'name:key=value', got {spec!r}")
    name, _, rest = spec.partition(":")
    settings = {}
    for item in filter(None, _items(rest)):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"{what} setting {item!r} in {spec!r} must read key=value")
        try:
            settings[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            settings[key] = value
    return name, settings


def _items(text: str) -> list[str]:
    """``key=value`` items separated by commas outside brackets."""
    items, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    return items
