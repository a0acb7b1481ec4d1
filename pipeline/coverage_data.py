"""Selection of simulation runs into the CFNN's training set (the paper's Section VI-2).

Falsification with the Coverage environment produces a database of runs, each with its samples
inside the envelope and its spread V_i. Runs with V_i < L_v are rejected; the rest are taken by a
uniform gridding of the normalised envelope, greedily: each step adds the run that occupies the
most grid cells not yet occupied, and runs are added while the modified L2-star discrepancy
(scipy.stats.qmc.discrepancy, method "MD") of the selected samples keeps improving.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import qmc

from lftgym.errors import ConfigError


@dataclass(frozen=True)
class RunSelection:
    """The runs chosen for training and how the discrepancy evolved while adding them."""

    indices: tuple[int, ...]
    """Database indices of the selected runs, in the order they were added."""
    discrepancy: tuple[float, ...]
    """MD discrepancy of the selected samples after each addition (lower is more uniform)."""
    rejected: tuple[int, ...]
    """Indices of runs rejected for a spread below the threshold."""
    occupied_cells: int
    """Grid cells occupied by the selected samples."""


def _discrepancy(unit: np.ndarray, max_points: int, rng: np.random.Generator) -> float:
    """MD discrepancy, on a fixed-size random subsample when there are many points (O(n^2))."""
    if unit.shape[0] > max_points:
        unit = unit[rng.choice(unit.shape[0], max_points, replace=False)]
    return float(qmc.discrepancy(np.clip(unit, 0.0, 1.0), method="MD"))


def select_runs(unit_samples: Sequence[np.ndarray], spreads, *, min_spread: float, bins: int = 3,
                patience: int = 2, max_points: int = 2000, seed: int | None = 0) -> RunSelection:
    """Greedy uniform-gridding selection of runs, stopped when the MD discrepancy stops improving.

    Parameters
    ----------
    unit_samples : sequence of arrays (n_i, d)
        Each run's in-envelope samples, normalised to the unit cube (``Envelope.normalise``).
    spreads : array (n_runs,)
        The spread V_i of each run; runs with ``V_i < min_spread`` (the paper's L_v) are rejected.
    bins : int
        Grid cells per dimension. Odd by default, so that a run clustered at the centre of the
        envelope (the operating point, where clustered runs sit) occupies one cell, not the
        2^d cells that meet at the centre of an even grid.
    patience : int
        Additions without a new best discrepancy after which the selection stops; the selection
        is cut back to the best point.
    max_points : int
        Subsample size for the discrepancy (its cost is quadratic in the number of points).
    """
    spreads = np.asarray(spreads, dtype=float)
    if len(unit_samples) != spreads.size:
        raise ConfigError(f"{len(unit_samples)} runs but {spreads.size} spreads")
    if bins < 1 or patience < 1 or max_points < 2:
        raise ConfigError("bins and patience must be >= 1 and max_points >= 2")
    rejected = tuple(int(i) for i in np.flatnonzero(spreads < min_spread))
    candidates = [i for i in range(spreads.size) if spreads[i] >= min_spread and len(unit_samples[i])]
    if not candidates:
        raise ConfigError(f"no run has a spread >= L_v = {min_spread:g} (largest: "
                          f"{spreads.max() if spreads.size else float('nan'):g}); lower L_v or search longer")
    rng = np.random.default_rng(seed)
    cells = {}
    for i in candidates:
        idx = np.clip((np.asarray(unit_samples[i]) * bins).astype(int), 0, bins - 1)
        cells[i] = set(map(tuple, idx))
    occupied: set[tuple[int, ...]] = set()
    chosen: list[int] = []
    history: list[float] = []
    best, since_best = np.inf, 0
    remaining = list(candidates)
    while remaining and since_best < patience:
        # Most new cells first; ties go to the larger spread.
        gains = [(len(cells[i] - occupied), spreads[i], -i) for i in remaining]
        pick = remaining[max(range(len(remaining)), key=lambda j: gains[j])]
        remaining.remove(pick)
        chosen.append(pick)
        occupied |= cells[pick]
        value = _discrepancy(np.concatenate([unit_samples[i] for i in chosen]), max_points, rng)
        history.append(value)
        if value < best:
            best, since_best = value, 0
        else:
            since_best += 1
    keep = int(np.argmin(history)) + 1
    final_cells = set().union(*(cells[i] for i in chosen[:keep]))
    return RunSelection(tuple(chosen[:keep]), tuple(history[:keep]), rejected, len(final_cells))
