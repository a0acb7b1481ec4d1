"""Input checks shared by the public entry points (not used inside hot loops).

One validation layer for what a user hands in: arrays (:func:`as_finite_array`: real, finite, of
the right shape) and settings (:func:`check_integer`, :func:`check_number`, :func:`check_seed`,
:func:`check_choice`, :func:`check_keywords`). The environments' constructors, the LTI and LFT
types, the study's settings and the commands' arguments all call these, so one kind of mistake
gets one kind of message: what was wrong, and what to pass instead.
"""

from __future__ import annotations

import inspect
import math
import numbers
import os
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from lftgym.errors import ConfigError, ShapeError

#: the largest seed numpy's generators take (a non-negative 64-bit integer, kept below 2**63)
MAX_SEED = 2**63 - 1


def as_finite_array(value, name: str, *, last_dim: int | None = None, ndim: int | None = None,
                    dtype=float) -> np.ndarray:
    """Return ``value`` as a real array: :class:`ConfigError` for entries of the wrong type,
    :class:`ShapeError` for NaN, inf or a wrong shape.

    Complex entries are refused (their imaginary parts would be dropped silently), as are strings
    and other objects that are not numbers.

    Parameters
    ----------
    value : array_like
        The input.
    name : str
        Its name, used in the error message.
    last_dim : int, optional
        Required size of the last axis.
    ndim : int, optional
        Required number of dimensions.
    """
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:            # ragged nesting
        raise ConfigError(f"{name} must be an array of real numbers, got {_describe(value)}") from exc
    if raw.dtype.kind == "c":
        raise ConfigError(f"{name} has complex entries; pass real numbers (the real part, if the "
                         "imaginary parts are rounding)")
    if raw.dtype.kind not in "biuf":
        try:
            raw = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{name} must be an array of real numbers, got {_describe(value)}") from exc
    arr = raw.astype(dtype, copy=False)
    if ndim is not None and arr.ndim != ndim:
        raise ShapeError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise ShapeError(f"{name} must have last dimension {last_dim}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ShapeError(f"{name} contains {bad} NaN or inf value(s); pass finite numbers")
    return arr


def _describe(value: Any) -> str:
    """``str 'abc'``: the type and a short repr, for messages."""
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def _interval(low, high, open_low: bool, open_high: bool) -> str:
    lo = "-inf" if low is None else f"{low}" if isinstance(low, int) else f"{low:g}"
    hi = "inf" if high is None else f"{high}" if isinstance(high, int) else f"{high:g}"
    return f"{'(' if open_low or low is None else '['}{lo}, {hi}{')' if open_high or high is None else ']'}"


def check_integer(value: Any, name: str, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]``; :class:`ConfigError` otherwise.

    Booleans, floats (also 1.0 or 1.5: no silent rounding), strings and NaN are refused.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{name} must be an integer, got {_describe(value)}")
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise ConfigError(f"{name} must be an integer in {_interval(low, high, False, False)}, got {value}")
    return value


def check_number(value: Any, name: str, *, low: float | None = None, high: float | None = None,
                 open_low: bool = False, open_high: bool = False, finite: bool = True) -> float:
    """``value`` as a float in the interval from ``low`` to ``high``; :class:`ConfigError` otherwise.

    Parameters
    ----------
    value : Any
        A real number (an int is taken as a float; booleans, complex numbers and strings are not).
    name : str
        The setting's name, for the message.
    low, high : float, optional
        Bounds of the interval (None: unbounded on that side).
    open_low, open_high : bool
        Whether the bound itself is excluded.
    finite : bool
        Refuse inf (NaN is always refused).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name} must be a real number, got {_describe(value)}")
    value = float(value)
    if math.isnan(value) or (finite and math.isinf(value)):
        raise ConfigError(f"{name} must be a finite number, got {value}")
    below = low is not None and (value <= low if open_low else value < low)
    above = high is not None and (value >= high if open_high else value > high)
    if below or above:
        raise ConfigError(f"{name} must lie in {_interval(low, high, open_low, open_high)}, got {value:g}")
    return value


def check_seed(value: Any, name: str = "seed") -> int | None:
    """A seed for numpy and torch: None or an integer in ``[0, 2**63 - 1]``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value <= MAX_SEED:
        raise ConfigError(f"{name} must be a non-negative integer (below 2**63) or None, got {_describe(value)}")
    return int(value)


def check_choice(value: Any, name: str, choices: Iterable[Any]) -> Any:
    """``value`` if it is one of ``choices``; :class:`ConfigError` listing them otherwise."""
    choices = tuple(choices)

    def same(c: Any) -> bool:
        try:
            return (isinstance(value, type(c)) and isinstance(value, bool) == isinstance(c, bool)
                    and bool(value == c))
        except (TypeError, ValueError):                 # an array compared to a name
            return False

    if not any(same(c) for c in choices):
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, choices))}, got {_describe(value)}")
    return value


def check_names(value: Any, name: str) -> tuple[str, ...]:
    """A sequence of strings (not one bare string, whose letters would be taken as names)."""
    if isinstance(value, str) or not isinstance(value, Iterable) or isinstance(value, Mapping):
        raise ConfigError(f"{name} must be a list of names, got {_describe(value)}"
                          + (f"; write [{value!r}]" if isinstance(value, str) else ""))
    names = tuple(value)
    bad = [v for v in names if not isinstance(v, str)]
    if bad:
        raise ConfigError(f"{name} must hold names (strings), got {bad!r}")
    return names


def check_keywords(target: Callable, kwargs: Mapping[str, Any], what: str) -> None:
    """:class:`ConfigError` naming the keywords of ``kwargs`` that ``target`` does not take.

    Parameters
    ----------
    target : callable
        A function or class (its ``__init__``); a ``**kwargs`` parameter accepts any keyword.
    kwargs : mapping
        The keyword arguments to be passed.
    what : str
        What is being built, for the message (e.g. ``"the 'lti' pair"``).
    """
    params = inspect.signature(target).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    accepted = [n for n, p in params.items()
                if p.kind in (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
                and n != "self"]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ConfigError(f"unknown keyword argument(s) {', '.join(map(repr, unknown))} for {what}; "
                          f"it takes {', '.join(accepted)}")


def available_memory() -> int | None:
    """Bytes of memory free for new processes (``MemAvailable`` on Linux), None where unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None
