"""Selection of simulation runs into the CFNN's training set (the paper's Section VI-2).

Falsification with the Coverage environment produces a database of runs (:class:`CoverageData`),
each with its samples inside the envelope and its spread V_i. Runs with V_i < L_v are rejected (:func:`default_min_spread`
derives L_v from the envelope when none is given); from the rest, runs are added one at a time
while the modified L2-star discrepancy (MD, as scipy.stats.qmc.discrepancy with method "MD";
lower is more uniform) of the selected samples keeps improving: the selection stops after
``patience`` additions without a new best MD and is cut back to the best. The order of additions
is

- ``"grid"`` (the paper's uniform gridding): the normalised envelope is cut into ``bins`` cells per
  variable; each step adds the run that occupies the most cells still empty, ties (e.g. once every
  reachable cell is occupied) going to the run that leaves the cell counts most even (the least
  sum of squared cell shares);
- ``"discrepancy"``: each step adds the run that gives the lowest MD.

The MD of a union of runs is computed exactly from per-run sums: with ``a_ik = |x_ik - 1/2|``,
``MD^2 = (19/12)^d - (2/n) sum_i f(x_i) + (1/n^2) sum_ij g(x_i, x_j)``,
``f(x) = prod_k (5/3 - a_k/4 - a_k^2/4)``,
``g(x, y) = prod_k (15/8 - a_k/4 - b_k/4 - 3|x_k - y_k|/4 + |x_k - y_k|^2/2)``
(Hickernell 1998), so the sums of f over each run and of g over each pair of runs are formed once and
every candidate set is scored in O(1). The pair sums cost (total samples)^2 kernel entries, so
with more than ``md_samples`` samples in the database the MD is taken over every ``stride``-th sample
of each run (consecutive samples of a flight, one sample time apart, are strongly correlated).

From the selected runs come the SLTV descriptions the IQC analysis is given (:func:`sltv_bounds`):
ranges over every stored sample and the operating point, rates over samples that are
consecutive in the simulation only (:func:`ranges_and_increments`, also the CFNN's bounds of mu);
:func:`scale_bounds` shrinks that box about its centre (the study's gamma against the box).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lftgym.errors import ConfigError


@dataclass
class CoverageData:
    """The simulation database after the search: per run its in-envelope samples and spread.

    Attributes
    ----------
    runs : list of arrays (n_i, n + nu)
        ``z_bar = [x_bar; u_bar]`` samples of each run inside the envelope, in time order.
    steps : list of int arrays (n_i,)
        Each sample's index in its simulation: samples ``j, j + 1`` of a run are consecutive in
        time only where their steps differ by one (the samples outside H in between are removed).
    unit : list of arrays (n_i, d)
        The same samples as envelope variables normalised to the unit cube.
    spreads : array (n_runs,)
        Spread V_i of each run.
    uniform_spread : float
        ``V_H``: the spread of a run of the full horizon whose samples are uniform over H (the
        scale of the default L_v, :func:`default_min_spread`).
    curve : array or None
        Best spread so far per simulation of the search (None for random runs).
    n_simulations : int
        Simulations spent (search plus replay).
    method : str
        How the runs were produced.
    extras : dict
        What the production reports beside (e.g. the search's best spread).
    psi_ref : list of arrays (n_i,) or None
        The reference heading of each sample (UAS): ``runs`` hold the state relative to the path
        (:func:`lftgym.systems.uas.reference.relative_state`), so a sample's absolute heading is
        its ``psi`` plus ``psi_ref``. None where the runs have no path (the small systems).
    """

    runs: list[np.ndarray]
    steps: list[np.ndarray]
    unit: list[np.ndarray]
    spreads: np.ndarray
    uniform_spread: float
    curve: np.ndarray | None
    n_simulations: int
    method: str
    extras: dict = field(default_factory=dict)
    psi_ref: list[np.ndarray] | None = None

    def subset(self, indices: Sequence[int]) -> CoverageData:
        """The database of the runs ``indices`` only (e.g. the selected ones), in that order."""
        pick = list(indices)
        return CoverageData([self.runs[i] for i in pick], [self.steps[i] for i in pick],
                            [self.unit[i] for i in pick], self.spreads[pick] if pick else self.spreads[:0],
                            self.uniform_spread, self.curve, self.n_simulations, self.method, dict(self.extras),
                            None if self.psi_ref is None else [self.psi_ref[i] for i in pick])


def uniform_spread(lower: np.ndarray, upper: np.ndarray, horizon: int) -> float:
    """``V_H``: the expected spread of ``horizon`` samples uniform over the box ``[lower, upper]``.

    ``lower``, ``upper`` are the bounds of the state deviations from the operating point; the
    spread weighs each deviation by the inverse squared width (the Coverage env's V), and a
    uniform deviation on ``[a, b]`` has ``E[x^2] = (a^2 + a b + b^2) / 3``.
    """
    a, b = np.asarray(lower, float), np.asarray(upper, float)
    width = np.maximum(b - a, 1e-12)
    return float(horizon * np.sum((a * a + a * b + b * b) / (3.0 * width ** 2)))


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
    method: str = "grid"
    """Order of additions: ``"grid"`` or ``"discrepancy"`` (module docstring)."""
    min_spread: float = 0.0
    """The threshold L_v applied."""
    stride: int = 1
    """Every ``stride``-th sample of each run entered the MD."""


def default_min_spread(uniform_spread: float, fraction: float) -> float:
    """The default spread threshold ``L_v = fraction^2 * V_H``.

    ``V_H`` (``uniform_spread``) is the spread of a run of the full horizon whose samples are
    uniform over the envelope H; ``fraction^2 * V_H`` is that of a run uniform over H shrunk by
    ``fraction`` about the operating point (the spread is quadratic in the deviations). A run
    below it is, in the mean square over the whole horizon, no further from the operating point
    than such a small central box: its samples cluster about trim, or it left H early and
    contributes few samples, which are the runs Section VI-2 rejects.

    Parameters
    ----------
    uniform_spread : float
        ``V_H``, e.g. :attr:`CoverageData.uniform_spread`.
    fraction : float
        Linear size of the central box, a fraction of H in [0, 1].
    """
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"the L_v fraction must lie in [0, 1], got {fraction}")
    return float(fraction ** 2 * uniform_spread)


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


def _cells(unit: np.ndarray, bins: int) -> np.ndarray:
    """Flat grid-cell index of each sample of the unit cube, ``bins`` cells per variable."""
    idx = np.clip((np.clip(unit, 0.0, 1.0) * bins).astype(np.int64), 0, bins - 1)
    return np.ravel_multi_index(idx.T, (bins,) * unit.shape[1]) if unit.shape[1] else np.zeros(len(unit), int)


def select_runs(unit_samples: Sequence[np.ndarray], spreads, *, min_spread: float, method: str = "grid",
                bins: int = 3, patience: int = 2, md_samples: int = 8000) -> RunSelection:
    """Runs added in the ``method``'s order while the MD discrepancy improves (module docstring).

    Parameters
    ----------
    unit_samples : sequence of arrays (n_i, d)
        Each run's in-envelope samples, normalised to the unit cube (``Envelope.normalise``).
    spreads : array (n_runs,)
        The spread V_i of each run; runs with ``V_i < min_spread`` (the paper's L_v) are rejected.
    method : {"grid", "discrepancy"}
        Order of additions: the paper's uniform gridding, or the lowest MD each step.
    bins : int
        Grid cells per dimension (of the gridding, and of the reported occupancy).
    patience : int
        Additions without a new best discrepancy after which the selection stops; the selection
        is cut back to the best point.
    md_samples : int
        Most samples entering the MD: beyond it every ``stride``-th sample of each run is used.
    """
    spreads = np.asarray(spreads, dtype=float)
    if len(unit_samples) != spreads.size:
        raise ConfigError(f"{len(unit_samples)} runs but {spreads.size} spreads")
    if method not in ("grid", "discrepancy"):
        raise ConfigError(f"selection method must be 'grid' or 'discrepancy', got {method!r}")
    if bins < 1 or patience < 1 or md_samples < 1:
        raise ConfigError("bins, patience and md_samples must be >= 1")
    rejected = tuple(int(i) for i in np.flatnonzero(spreads < min_spread))
    candidates = [i for i in range(spreads.size) if spreads[i] >= min_spread and len(unit_samples[i])]
    if not candidates:
        raise ConfigError(f"no run has a spread >= L_v = {min_spread:g} (largest: "
                          f"{spreads.max() if spreads.size else float('nan'):g}); lower L_v or search longer")
    total = sum(len(unit_samples[i]) for i in candidates)
    stride = max(1, -(-total // int(md_samples)))
    sums = _RunSums([np.asarray(unit_samples[i], float)[::stride] for i in candidates])
    cells = [_cells(np.asarray(unit_samples[i], float), bins) for i in candidates]
    occupied_ids, inverse = np.unique(np.concatenate(cells), return_inverse=True)
    counts = np.zeros((len(candidates), occupied_ids.size))
    np.add.at(counts, (np.repeat(np.arange(len(candidates)), [len(c) for c in cells]), inverse), 1.0)
    chosen: list[int] = []                      # positions in candidates
    n = f = g = 0.0
    filled = np.zeros(occupied_ids.size)        # cell counts of the selected samples
    history: list[float] = []
    best, since_best = np.inf, 0
    remaining = np.arange(len(candidates))
    while remaining.size and since_best < patience:
        cross = sums.g[np.ix_(remaining, chosen)].sum(axis=1) if chosen else np.zeros(remaining.size)
        scores = sums.discrepancy(n + sums.n[remaining], f + sums.f[remaining],
                                  g + 2 * cross + sums.g[remaining, remaining])
        if method == "discrepancy":
            k = int(np.argmin(scores))          # ties go to the earlier run
        else:
            new_cells = ((filled == 0) & (counts[remaining] > 0)).sum(axis=1)
            after = filled + counts[remaining]
            evenness = np.sum(after ** 2, axis=1) / after.sum(axis=1) ** 2
            k = int(np.lexsort((evenness, -new_cells))[0])
        pick = int(remaining[k])
        g += 2 * cross[k] + sums.g[pick, pick]
        n, f = n + sums.n[pick], f + sums.f[pick]
        filled += counts[pick]
        chosen.append(pick)
        remaining = np.delete(remaining, k)
        history.append(float(scores[k]))
        if scores[k] < best:
            best, since_best = scores[k], 0
        else:
            since_best += 1
    keep = int(np.argmin(history)) + 1
    indices = tuple(candidates[i] for i in chosen[:keep])
    occupied = int(np.count_nonzero(counts[chosen[:keep]].sum(axis=0)))
    return RunSelection(indices, tuple(history[:keep]), rejected, occupied, method, float(min_spread), stride)


def ranges_and_increments(values: Sequence[np.ndarray], steps: Sequence[np.ndarray]
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range and largest increment of sampled signals over runs with gaps (the data of an SLTV description).

    A pair of stored samples counts as an increment only where both belong to one run and their
    simulation steps differ by one, so no increment spans samples removed in between (outside H,
    or a diverged stretch) nor the end of one run and the start of the next.

    Parameters
    ----------
    values : sequence of arrays (n_i, k)
        The signals at the stored samples of each run, in time order (runs without samples are
        skipped).
    steps : sequence of int arrays (n_i,)
        Each sample's simulation step (:attr:`CoverageData.steps`).

    Returns
    -------
    lower, upper : arrays (k,)
        ``min`` and ``max`` of each signal over every stored sample.
    rate : array (k,)
        ``max |v(k+1) - v(k)|`` of each signal over samples consecutive in the simulation.

    Raises
    ------
    ConfigError
        No run has a sample, or no two samples are consecutive.
    """
    runs = [(np.asarray(v), np.asarray(k)) for v, k in zip(values, steps) if len(v)]
    if not runs:
        raise ConfigError("no coverage sample was selected; the parameter bounds cannot be taken from data")
    every = np.concatenate([v for v, _ in runs])
    step = np.concatenate([k for _, k in runs])
    run = np.repeat(np.arange(len(runs)), [len(v) for v, _ in runs])
    consecutive = (np.diff(step) == 1) & (np.diff(run) == 0)
    if not consecutive.any():
        raise ConfigError("no two selected samples are consecutive in time: the rate bounds cannot be "
                          "taken from data; select longer runs (coverage.n_segments, segment_steps)")
    rate = np.abs(np.diff(every, axis=0))[consecutive].max(axis=0)
    return every.min(axis=0), every.max(axis=0), rate


def sltv_bounds(runs, of_z, names, margin: float) -> dict:
    """Range and largest increment of each parameter over the selected runs (SLTV descriptions).

    The range is ``[min, max]`` of the parameters over every stored sample of the runs (the
    samples inside H) and the operating point (``z_bar = 0``, where every falsification run of
    ``Delta_E`` starts), widened by ``margin * (max - min)`` on both sides; the rate is the largest
    ``|v(k+1) - v(k)|`` over samples consecutive in the simulation (:func:`ranges_and_increments`),
    times ``1 + margin``. Each entry records the ``margin``.

    Parameters
    ----------
    runs : CoverageData
        The selected runs (their samples and simulation steps).
    of_z : callable
        ``z_bar -> parameters`` (rho = W1 z_bar, eq. (10), or the CFNN's mu = eta(rho), eq. (11)).
    names : sequence of str
        Parameter names, in the order of ``of_z``'s columns.
    margin : float
        Relative margin (``iqc.margin``).
    """
    stored = [(z, k) for z, k in zip(runs.runs, runs.steps) if len(z)]
    lo, hi, rate = ranges_and_increments([of_z(z) for z, _ in stored], [k for _, k in stored])
    trim = of_z(np.zeros((1, runs.runs[0].shape[1])))[0]
    lo, hi = np.minimum(lo, trim), np.maximum(hi, trim)
    rate = rate * (1.0 + margin)
    pad = margin * (hi - lo)
    return {n: {"range": [float(lo[i] - pad[i]), float(hi[i] + pad[i])], "rate": float(rate[i]),
                "margin": float(margin)} for i, n in enumerate(names)}


def scale_bounds(bounds: dict, scale: float) -> dict:
    """SLTV descriptions with each range scaled by ``scale`` about its centre, the rates kept.

    ``[c - scale h, c + scale h]`` for a range ``[c - h, c + h]`` (``scale`` 1: the data's box).
    A smaller box certifies a smaller set: the error envs end a run whose model scheduling leaves
    the box they are given, so fewer runs are admissible.

    Parameters
    ----------
    bounds : dict
        Per block ``{"range": [lower, upper], "rate": r, ...}`` (:func:`sltv_bounds`).
    scale : float
        In ``(0, 1]``.
    """
    if not 0.0 < scale <= 1.0:
        raise ConfigError(f"a box scale must lie in (0, 1], got {scale}")
    out = {}
    for name, b in bounds.items():
        centre, half = 0.5 * (b["range"][0] + b["range"][1]), 0.5 * (b["range"][1] - b["range"][0])
        out[name] = {**b, "range": [centre - scale * half, centre + scale * half]}
    return out


def coverage_summary(cov: CoverageData, sel: RunSelection, names: Sequence[str], variables: Sequence[str], *,
                     state_names: Sequence[str], z0: np.ndarray, dt: float) -> dict:
    """The database, the selection, the spans of H and the rate check, as the study reports them.

    ``range_fraction``: per selection variable, the share of the envelope's range that the
    selected samples span (``max - min`` of the normalised samples). ``rate_check`` (systems
    with states ``p`` and ``phi``, the UAS): the largest increment of ``phi`` per sample over
    consecutive samples of the selected runs beside its kinematic counterparts, ``max |p| dt``
    and ``max |phi_dot| dt`` with ``phi_dot = p + (q sin phi + r cos phi) tan theta``.

    Parameters
    ----------
    cov : CoverageData
        The whole database.
    sel : RunSelection
        The selection from it (:func:`select_runs`).
    names, variables : sequence of str
        The envelope's variables (the columns of ``cov.unit``) and the selection variables.
    state_names : sequence of str
        The system's states (the first columns of the samples ``z_bar``).
    z0 : array (n + nu,)
        The operating point ``[x0; u0]``.
    dt : float
        Sample time.
    """
    unit = np.concatenate([cov.unit[i] for i in sel.indices]) if sel.indices else np.zeros((0, len(names)))
    span = np.ptp(unit, axis=0) if len(unit) else np.zeros(len(names))
    selected = cov.subset(sel.indices)
    states = list(state_names)
    rate_check = {}
    if {"p", "q", "r", "phi", "theta"} <= set(states) and selected.runs:
        z = np.concatenate(selected.runs)
        ip, iq, ir, iphi, ith = (states.index(v) for v in ("p", "q", "r", "phi", "theta"))
        x = z + z0
        euler = x[:, ip] + (x[:, iq] * np.sin(x[:, iphi]) + x[:, ir] * np.cos(x[:, iphi])) * np.tan(x[:, ith])
        rate = ranges_and_increments([run[:, [iphi]] for run in selected.runs], selected.steps)[2]
        rate_check["phi"] = {"rate": float(rate[0]),
                             "p_max_dt": float(np.abs(x[:, ip]).max() * dt),
                             "phi_dot_max_dt": float(np.abs(euler).max() * dt)}
    return {"method": cov.method, "n_runs": len(cov.runs), "n_simulations": cov.n_simulations,
            "rejected": len(sel.rejected), "L_v": sel.min_spread, "uniform_spread": cov.uniform_spread,
            "selection": sel.method, "selected": list(sel.indices), "n_runs_selected": len(sel.indices),
            "n_samples": int(sum(len(r) for r in selected.runs)),
            "range_fraction": {v: float(span[names.index(v)]) for v in variables},
            "rate_check": rate_check, "discrepancy": list(sel.discrepancy), "md_stride": sel.stride,
            "occupied_cells": sel.occupied_cells,
            "spreads": cov.spreads.tolist(), "curve": None if cov.curve is None else cov.curve.tolist(),
            "unit_samples": unit, "variables": list(names), **cov.extras}
