"""Checks of the agents' settings, made before anything runs: integers, numbers, seeds, memory.

Every check returns the value in its plain Python type or raises a one-line
:class:`~lftgym.errors.ConfigError` that names the setting, what it must be and what it got.
:func:`check_memory` compares an estimate of what a run will hold in memory with what the machine
has free, so that a population or a budget too large for the machine is refused at once instead
of swapping or running for hours.
"""

from __future__ import annotations

import math

import numpy as np

from lftgym._checks import available_memory
from lftgym.errors import ConfigError

#: bytes one stored simulation (an :class:`~agents.base.Evaluation`) takes besides its parameters:
#: the object and its info dict of a few scalars (tracemalloc over 4000 Monte Carlo simulations of
#: lti-4, lti-20 and the quadratic test env: 450 to 580 bytes), doubled for the copies an agent
#: keeps (CMA-ES: its unsaved batches and the storage's trial cache)
EVALUATION_BYTES = 1024
#: bytes per parameter of a stored simulation (a Python float in a list: 24 + 8)
PARAM_BYTES = 32


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_int(value, name: str, minimum: int, maximum: int | None = None) -> int:
    """``value`` as an int, unless it is not an integer in ``[minimum, maximum]`` (ConfigError)."""
    if not _is_int(value) or value < minimum or (maximum is not None and value > maximum):
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ConfigError(f"{name} must be an integer {bound}, got {value!r}")
    return int(value)


def check_budget(budget) -> int:
    """``budget`` as an int, unless it is not an integer number of simulations >= 1 (ConfigError)."""
    if not _is_int(budget):
        raise ConfigError(f"budget must be an integer number of simulations, got {budget!r}")
    if budget < 1:
        raise ConfigError(f"budget must be at least 1 simulation, got {budget}")
    return int(budget)


def check_seed(seed) -> int | None:
    """``seed`` as an int (or None), unless it is not an integer >= 0 (numpy's seeds; ConfigError)."""
    if seed is None:
        return None
    if not _is_int(seed) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0 or None, got {seed!r}")
    return int(seed)


def check_float(value, name: str, low: float = -math.inf, high: float = math.inf, *,
                open_low: bool = False, open_high: bool = False, finite: bool = True) -> float:
    """``value`` as a float, unless it is not a real number in its range (ConfigError).

    Parameters
    ----------
    low, high : float
        The range; ``open_low`` / ``open_high`` exclude its ends.
    finite : bool
        Refuse +-inf (NaN is always refused).
    """
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))
    x = float(value) if ok else math.nan
    if ok and not math.isnan(x) and (math.isfinite(x) or not finite):
        above = x > low if open_low else x >= low
        below = x < high if open_high else x <= high
        if above and below:
            return x
    rng = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    kind = "a finite number" if finite else "a number"
    raise ConfigError(f"{name} must be {kind} in {rng}, got {value!r}")


def check_bool(value, name: str) -> bool:
    """``value`` as a bool, unless it is not True or False (ConfigError)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def evaluations_bytes(budget: int, param_dim: int) -> int:
    """Bytes that ``budget`` stored simulations of ``param_dim`` parameters take in a result."""
    return budget * (EVALUATION_BYTES + PARAM_BYTES * param_dim)


def check_memory(needed: int, what: str, hint: str, processes: int = 1) -> None:
    """Refuse a run that needs more memory than the machine has free.

    Parameters
    ----------
    needed : int
        Estimated peak bytes of one process.
    what : str
        What needs it, named in the message (e.g. ``"--budget 10**9 (the stored simulations)"``).
    hint : str
        What to do instead.
    processes : int
        Processes that each need ``needed`` at once.

    Raises
    ------
    ConfigError
        If ``needed * processes`` exceeds the available memory.
    """
    free = available_memory()
    total = needed * processes
    if free is not None and total > free:
        each = f" ({processes} processes of {_gb(needed)} each)" if processes > 1 else ""
        raise ConfigError(f"{what} needs about {_gb(total)} of memory{each}, but {_gb(free)} is free; "
                          f"{hint}")


def _gb(n: float) -> str:
    return f"{n / 2**30:.3g} GB" if n >= 2**27 else f"{n / 2**20:.3g} MB"
