"""Selection of simulation runs into the CFNN's training set (the paper's Section VI-2).

Falsification with the Coverage environment produces a database of runs, each with its samples
inside the envelope and its spread V_i. Runs with V_i < L_v are rejected; from the rest, runs are
added greedily, each step the one that leaves the selected samples most uniform, while the modified
L2-star discrepancy (MD, as scipy.stats.qmc.discrepancy with method "MD") keeps improving; the
occupied cells of a uniform grid of the normalised envelope are reported beside it.

The MD of a union of runs is computed exactly from per-run sums: with ``a_ik = |x_ik - 1/2|``,
``MD^2 = (19/12)^d - (2/n) sum_i f(x_i) + (1/n^2) sum_ij g(x_i, x_j)``,
``f(x) = prod_k (5/3 - a_k/4 - a_k^2/4)``,
``g(x, y) = prod_k (15/8 - a_k/4 - b_k/4 - 3|x_k - y_k|/4 + |x_k - y_k|^2/2)``
(Hickernell 1998), so the sums of f over each run and of g over each pair of runs are formed once and
every candidate set is scored in O(1); the greedy order needs no subsampling.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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


class _RunSums:
    """Per-run sums of the MD kernel (module docstring): ``f_r`` per run, ``g_rs`` per pair of runs."""

    def __init__(self, runs: Sequence[np.ndarray], chunk: float = 4e6) -> None:
        """``runs``: non-empty arrays (n_r, d); the pair sums take ``chunk`` kernel entries at a time."""
        runs = [np.clip(np.asarray(r, float), 0.0, 1.0) for r in runs]
        self.d = runs[0].shape[1]
        self.n = np.array([len(r) for r in runs])
        self.f = np.array([np.prod(5 / 3 - np.abs(r - 0.5) / 4 - (r - 0.5) ** 2 / 4, axis=1).sum()
                           for r in runs])
        every = np.concatenate(runs)
        a = np.abs(every - 0.5)
        starts = np.r_[0, np.cumsum(self.n)[:-1]]
        rows = max(1, int(chunk // len(every)))
        self.g = np.zeros((len(runs), len(runs)))
        for i, r0 in enumerate(starts):
            for c0 in range(r0, r0 + self.n[i], rows):
                c1 = min(c0 + rows, r0 + self.n[i])
                kernel = np.ones((c1 - c0, len(every)))
                for k in range(self.d):
                    diff = np.abs(every[c0:c1, k, None] - every[None, :, k])
                    kernel *= (15 / 8 - a[c0:c1, k, None] / 4 - a[None, :, k] / 4
                               - 3 * diff / 4 + diff ** 2 / 2)
                self.g[i] += np.add.reduceat(kernel.sum(axis=0), starts)

    def discrepancy(self, n: np.ndarray, f: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The MD discrepancy (squared, as scipy returns it) of sets of ``n`` samples with sums f, g."""
        return (19 / 12) ** self.d - 2 * f / n + g / n ** 2


def select_runs(unit_samples: Sequence[np.ndarray], spreads, *, min_spread: float, bins: int = 3,
                patience: int = 2) -> RunSelection:
    """Greedy selection of runs by MD discrepancy, stopped when it stops improving.

    Parameters
    ----------
    unit_samples : sequence of arrays (n_i, d)
        Each run's in-envelope samples, normalised to the unit cube (``Envelope.normalise``).
    spreads : array (n_runs,)
        The spread V_i of each run; runs with ``V_i < min_spread`` (the paper's L_v) are rejected.
    bins : int
        Grid cells per dimension of the reported occupancy.
    patience : int
        Additions without a new best discrepancy after which the selection stops; the selection
        is cut back to the best point.
    """
    spreads = np.asarray(spreads, dtype=float)
    if len(unit_samples) != spreads.size:
        raise ConfigError(f"{len(unit_samples)} runs but {spreads.size} spreads")
    if bins < 1 or patience < 1:
        raise ConfigError("bins and patience must be >= 1")
    rejected = tuple(int(i) for i in np.flatnonzero(spreads < min_spread))
    candidates = [i for i in range(spreads.size) if spreads[i] >= min_spread and len(unit_samples[i])]
    if not candidates:
        raise ConfigError(f"no run has a spread >= L_v = {min_spread:g} (largest: "
                          f"{spreads.max() if spreads.size else float('nan'):g}); lower L_v or search longer")
    sums = _RunSums([unit_samples[i] for i in candidates])
    chosen: list[int] = []                      # positions in candidates
    n = f = g = 0.0
    history: list[float] = []
    best, since_best = np.inf, 0
    remaining = np.arange(len(candidates))
    while remaining.size and since_best < patience:
        cross = sums.g[np.ix_(remaining, chosen)].sum(axis=1) if chosen else 0.0
        scores = sums.discrepancy(n + sums.n[remaining], f + sums.f[remaining],
                                  g + 2 * cross + sums.g[remaining, remaining])
        k = int(np.argmin(scores))              # ties go to the earlier run
        pick = int(remaining[k])
        g += 2 * (cross[k] if chosen else 0.0) + sums.g[pick, pick]
        n, f = n + sums.n[pick], f + sums.f[pick]
        chosen.append(pick)
        remaining = np.delete(remaining, k)
        history.append(float(scores[k]))
        if scores[k] < best:
            best, since_best = scores[k], 0
        else:
            since_best += 1
    keep = int(np.argmin(history)) + 1
    indices = tuple(candidates[i] for i in chosen[:keep])
    selected = np.clip(np.concatenate([unit_samples[i] for i in indices]), 0.0, 1.0)
    cells = {tuple(c) for c in np.clip((selected * bins).astype(int), 0, bins - 1)}
    return RunSelection(indices, tuple(history[:keep]), rejected, len(cells))
