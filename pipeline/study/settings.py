"""Typed settings from TOML: nested dataclasses, with errors that name the offending key."""

from __future__ import annotations

import tomllib
import types
import typing
from dataclasses import MISSING, fields, is_dataclass, replace
from pathlib import Path
from collections.abc import Collection, Mapping
from typing import Any, TypeVar

from lftgym._checks import check_choice, check_integer, check_number, check_seed
from lftgym.errors import ConfigError

T = TypeVar("T")


def _check_value(value: Any, annotation: Any, key: str) -> Any:
    """Validate ``value`` against a field annotation (scalars, lists, tuples, unions, dataclasses)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(annotation):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _check_value(value, option, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{key}: none of the allowed types fit {value!r}")
    if is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {type(value).__name__}")
        return from_mapping(annotation, value, prefix=key)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(annotation)
        item = args[0] if args else Any
        checked = [_check_value(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(checked) if origin is tuple else checked
    if annotation is Any:
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {type(value).__name__} {value!r}")
        return value
    if annotation in (str, bool):
        if not isinstance(value, annotation):
            raise ConfigError(f"{key} must be a {annotation.__name__}, got {type(value).__name__} {value!r}")
        return value
    return value


def _check_rule(value: Any, annotation: Any, key: str, rule: Mapping[str, Any]) -> None:
    """The range, choice or seed ``rule`` of a value already of its annotated type.

    A rule holds ``low``, ``high``, ``open_low``, ``open_high`` (numbers and each item of a list of
    numbers), ``choices`` (strings) and ``seed`` (an integer seed: 0 .. 2**63 - 1). Every float is
    checked finite, rule or not.
    """
    if value is None:
        return
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(annotation):
            if option is not type(None):
                try:
                    _check_value(value, option, key)
                except ConfigError:
                    continue
                return _check_rule(value, option, key, rule)
        return
    if origin in (list, tuple):
        item = (typing.get_args(annotation) or (Any,))[0]
        for i, v in enumerate(value):
            _check_rule(v, item, f"{key}[{i}]", rule)
        return
    bounds = {k: rule[k] for k in ("low", "high") if k in rule}
    if annotation is int:
        if rule.get("seed"):
            check_seed(value, key)
        else:
            check_integer(value, key, **bounds)
    elif annotation is float:
        check_number(value, key, **bounds, open_low=rule.get("open_low", False),
                     open_high=rule.get("open_high", False))
    elif annotation is str and "choices" in rule:
        check_choice(value, key, rule["choices"])


def check_fields(config: Any, rules: Mapping[str, Mapping[str, Any]], *, prefix: str = "") -> None:
    """Check every field of a (nested) settings dataclass: its type, then its rule in ``rules``.

    Parameters
    ----------
    config : dataclass instance
        The settings, with nested sections.
    rules : mapping
        Dotted key (``"pnlss.degree"``) -> rule (see :func:`_check_rule`).

    Raises
    ------
    ConfigError
        Naming the first field of the wrong type or out of its range.
    """
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(config, f.name)
        if is_dataclass(value):
            check_fields(value, rules, prefix=key)
            continue
        check_value(value, hints[f.name], key, rules.get(key, {}))


def check_value(value: Any, annotation: Any, key: str, rule: Mapping[str, Any]) -> None:
    """One value against its field annotation (as read from TOML) and its rule (:func:`_check_rule`)."""
    _check_value(value, annotation, key)
    _check_rule(value, annotation, key, rule)


def from_mapping(cls: type[T], data: dict[str, Any], *, prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        where = f" in [{prefix}]" if prefix else ""
        raise ConfigError(f"unknown key(s) {', '.join(repr(k) for k in unknown)}{where}; "
                          f"known keys: {', '.join(known)}")
    values = {}
    for name, value in data.items():
        values[name] = _check_value(value, hints[name], f"{prefix}.{name}" if prefix else name)
    missing = [f.name for f in known.values()
               if f.name not in values and f.default is MISSING and f.default_factory is MISSING]
    if missing:
        raise ConfigError(f"missing key(s) {missing}" + (f" in [{prefix}]" if prefix else ""))
    return cls(**values)


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML file; a missing, unreadable, binary or malformed file raises ConfigError."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a folder; name a TOML file of settings")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {path} does not exist") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not a text file (byte {exc.start} is not UTF-8); "
                          "name a TOML file of settings") from exc
    except OSError as exc:
        raise ConfigError(f"cannot read the config file {path} ({exc.strerror or exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def load(cls: type[T], path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> T:
    """Defaults of ``cls``, updated by a TOML file and then by ``overrides`` (same nesting)."""
    data: dict[str, Any] = {} if path is None else read_toml(path)
    config = from_mapping(cls, data)
    return merge(config, overrides or {})


def merge(config: T, overrides: dict[str, Any], *, prefix: str = "") -> T:
    """A copy of ``config`` with nested ``overrides`` applied and validated."""
    hints = typing.get_type_hints(type(config))
    changes = {}
    for name, value in overrides.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in hints:
            raise ConfigError(f"unknown key {key!r}")
        current = getattr(config, name)
        if is_dataclass(current) and isinstance(value, dict):
            changes[name] = merge(current, value, prefix=key)
        else:
            changes[name] = _check_value(value, hints[name], key)
    return replace(config, **changes)


def to_toml(config: Any, *, omit: Collection[str] = ()) -> str:
    """The settings written as TOML (tables for nested dataclasses; None values and the dotted keys
    ``omit`` left out)."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        return repr(v)

    def table(obj: Any, name: str) -> None:
        plain = [(f.name, getattr(obj, f.name)) for f in fields(obj)]
        if name:
            lines.append(f"\n[{name}]")
        for key, value in plain:
            if value is not None and not is_dataclass(value) and (f"{name}.{key}" if name else key) not in omit:
                lines.append(f"{key} = {scalar(value)}")
        for key, value in plain:
            if is_dataclass(value):
                table(value, f"{name}.{key}" if name else key)

    table(config, "")
    return "\n".join(lines).strip() + "\n"
