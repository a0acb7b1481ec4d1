"""The frozen-parameter lower bound: the worst H-inf norm of an LFT closed with constant parameters.

A constant parameter ``rho(k) = rho`` inside the SLTV box is admissible for every SLTV
description (its increments are 0, below any rate bound), and ``Delta_E = 0`` is admissible for
every norm-bounded block. The LFT closed with such a constant Delta is the LTI system
``lft.matrices(rho)``, whose l2 gain from zero initial state is its H-inf norm. So for every
frozen point, ``||G(rho)||_inf <= true robust gain <= gamma`` of any verified
:func:`pipeline.iqc.analyze`, and the worst frozen point gives the best such lower bound. A
verified gamma far above it is the multipliers' conservatism, or the gain that the parameters'
variation adds (which a frozen point cannot show), or both.

Every value this module reports is the gain of an admissible input at one frozen system: a
largest singular value that a frequency sweep evaluated at one frequency
(:func:`pipeline.iqc.hinf.hinf_norm`), or, on channels with a signal IQC
(:class:`~pipeline.iqc.uncertainty.BandedWhite`, whose inputs are white on a band), the gain of
one such signal (:func:`band_rms`, up to its quadrature error). So it is a lower bound however
coarse the sweep and however incomplete the search: the search (centre, corners, a grid, then a
pattern search from the worst point) only decides how good a lower bound it is.

A frozen point whose ``A(rho)`` is not Schur stable means that no finite gamma can be certified:
the IQC theorem certifies stability of every admissible loop, and this one is not stable (its
input-output gain may be finite only when the unstable mode is neither reachable from ``d`` nor
seen in ``y``). Such a point is reported (``stable`` False, ``gamma`` inf).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lftgym.errors import ConfigError
from lftgym.lft import LFT
from lftgym.statespace import StateSpace
from pipeline.iqc.hinf import hinf_norm
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded

SCREEN_GRID = 200
"""Uniform frequencies of the sweeps that screen every candidate point (plus the points clustered
at the poles); the value reported is the worst point's with the full sweeps (4000 frequencies for
the H-inf norm, 2000 for :func:`band_rms`)."""
MAX_POINTS = 4096
"""Largest grid (and number of corners) :func:`frozen_bound` evaluates by default."""


@dataclass(frozen=True)
class FrozenBound:
    """The worst frozen-parameter H-inf norm found over an SLTV box (:func:`frozen_bound`).

    Attributes
    ----------
    gamma : float
        ``max ||G(rho)||_inf`` over the points evaluated (a lower bound on the robust l2 gain);
        ``inf`` when some frozen point is unstable.
    point : dict of str to float
        The worst point, per block (norm-bounded blocks at 0): the most unstable one when
        ``stable`` is False.
    frequency : float
        Where the peak of the worst point lies (rad/sample; nan when unstable).
    found_by : str
        ``"centre"``, ``"corner"``, ``"grid"`` or ``"local search"``: which stage found the point.
    stable : bool
        Whether every frozen point evaluated is Schur stable.
    spectral_radius : float
        Of ``A`` at the worst point.
    n_evaluated, n_unstable : int
        Frozen systems evaluated, and how many of them were unstable.
    seconds : float
        Wall time of the search.
    """

    gamma: float
    point: dict[str, float]
    frequency: float
    found_by: str
    stable: bool
    spectral_radius: float
    n_evaluated: int
    n_unstable: int
    seconds: float

    def ratio(self, gamma: float | None) -> float | None:
        """``gamma / self.gamma``: how far an upper bound lies above this lower bound (None if undefined)."""
        if gamma is None or not (math.isfinite(self.gamma) and self.gamma > 0):
            return None
        return float(gamma) / self.gamma


def box(lft: LFT, uncertainties: Mapping[str, SLTV | NormBounded]) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper parameter values per block of ``lft``, in block order (0, 0 for norm-bounded blocks)."""
    missing = [b for b in lft.block_names if b not in uncertainties]
    unknown = sorted(set(uncertainties) - set(lft.block_names))
    if missing or unknown:
        raise ConfigError(f"the descriptions must name the LFT's blocks {list(lft.block_names)}: "
                          f"missing {missing}, unknown {unknown}")
    lo, hi = np.zeros(len(lft.block_names)), np.zeros(len(lft.block_names))
    for i, name in enumerate(lft.block_names):
        desc = uncertainties[name]
        if isinstance(desc, SLTV):
            lo[i], hi[i] = desc.bounds
        elif not isinstance(desc, NormBounded):
            raise ConfigError(f"block {name!r}: description must be SLTV or NormBounded, got "
                              f"{type(desc).__name__}")
    return lo, hi


def band_rms(system: StateSpace, columns: Sequence[int], omega: float, n_points: int = 2000) -> np.ndarray:
    """``sqrt((1 / omega) int_0^omega ||G(e^{iw}) e_j||^2 dw)`` per input j: gains of signals white on a band.

    The gain of an l2 signal on input ``j`` alone whose energy spectrum is flat on
    ``[-omega, omega]`` and zero outside (Parseval), by the trapezoidal rule on ``n_points``
    uniform frequencies and 25 around every pole with ``|p| > 0.5`` inside the band.
    """
    w = np.linspace(0.0, omega, n_points)
    poles = system.poles[np.abs(system.poles) > 0.5] if system.n else np.zeros(0)
    offsets = np.concatenate([[0.0], np.geomspace(1e-3, 30.0, 12)])
    near = [np.abs(np.angle(p)) + (1.0 - abs(p)) * np.concatenate([-offsets, offsets]) for p in poles]
    w = np.unique(np.clip(np.concatenate([w, *near]), 0.0, omega))
    cols = list(columns)
    resp = np.broadcast_to(system.D[:, cols].astype(complex), (len(w), system.D.shape[0], len(cols))).copy()
    if system.n:
        lhs = np.exp(1j * w)[:, None, None] * np.eye(system.n) - system.A
        resp += system.C @ np.linalg.solve(lhs, np.broadcast_to(system.B[:, cols].astype(complex),
                                                                 (len(w), system.n, len(cols))))
    power = np.sum(np.abs(resp) ** 2, axis=1)                     # (len(w), len(cols))
    area = np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(w)[:, None], axis=0)
    return np.sqrt(area / omega)


class _Evaluator:
    """Frozen systems of one LFT's performance channel, with a count of the points evaluated.

    Without signal IQCs the value of a point is the H-inf norm of its performance channel. With
    banded white channels (:class:`~pipeline.iqc.uncertainty.BandedWhite`) only signals white on
    their band are admitted on them, so the value is the larger of two gains of admissible
    signals: the H-inf norm from the other inputs (white channels at 0) and the largest
    :func:`band_rms` of a white channel alone.
    """

    def __init__(self, lft: LFT, performance: L2Gain | None, signals: Sequence[BandedWhite],
                 screen_grid: int) -> None:
        self.lft, self.screen_grid = lft, screen_grid
        self.inputs, self.outputs = (performance or L2Gain()).resolve(lft.nu, lft.ny)
        white = {c for s in signals for c in s.channels}
        unknown = sorted(white - set(self.inputs))
        if unknown:
            raise ConfigError(f"BandedWhite channel(s) {unknown} are not performance inputs {self.inputs}")
        self.plain = [k for k, i in enumerate(self.inputs) if i not in white]
        self.white = [([self.inputs.index(c) for c in s.channels], s.omega) for s in signals]
        self.count, self.unstable = 0, 0

    def system(self, rho: np.ndarray) -> StateSpace:
        M, nx = self.lft.matrices(rho), self.lft.nx
        return StateSpace(M[:nx, :nx], M[:nx, nx:][:, self.inputs], M[nx:, :nx][self.outputs],
                          M[nx:, nx:][np.ix_(self.outputs, self.inputs)], self.lft.dt or 1.0)

    def radii(self, points: np.ndarray) -> np.ndarray:
        """Spectral radius of ``A(rho)`` at each point (one batched eigenvalue call)."""
        nx = self.lft.nx
        if nx == 0:
            return np.zeros(len(points))
        A = self.lft.matrices(points)[..., :nx, :nx]
        return np.abs(np.linalg.eigvals(A)).max(axis=-1)

    def norm(self, rho: np.ndarray, full: bool = False) -> tuple[float, float]:
        """``(gain, w)``: the largest gain found at ``rho`` and its frequency (inf, nan when unstable).

        ``w`` is the peak of the H-inf part (nan when a white channel gives the value).
        """
        self.count += 1
        ss = self.system(rho)
        if ss.n and np.max(np.abs(ss.poles)) >= 1.0:
            self.unstable += 1
            return math.inf, math.nan
        value, w = 0.0, math.nan
        if self.plain:
            sub = StateSpace(ss.A, ss.B[:, self.plain], ss.C, ss.D[:, self.plain], ss.dt)
            value, w = hinf_norm(sub, **({} if full else {"n_grid": self.screen_grid, "n_refine": 2}))
        for cols, omega in self.white:
            rms = float(band_rms(ss, cols, omega, 2000 if full else self.screen_grid).max())
            if rms > value:
                value, w = rms, math.nan
        return float(value), float(w)


def _candidates(lo: np.ndarray, hi: np.ndarray, points_per_axis: int, max_points: int):
    """Centre, corners and the rest of the grid of the box, each with its label."""
    free = np.flatnonzero(hi > lo)
    n_grid = points_per_axis ** len(free)
    if max(n_grid, 2 ** len(free)) > max_points:
        raise ConfigError(f"the grid of {len(free)} parameters has {n_grid} points (and {2 ** len(free)} "
                          f"corners), above max_points = {max_points}; raise max_points or lower "
                          f"points_per_axis")
    centre = 0.5 * (lo + hi)
    out = [(centre, "centre")]

    def place(t):
        p = centre.copy()
        p[free] = lo[free] + (hi[free] - lo[free]) * np.asarray(t)
        return p

    if not free.size:
        return out
    out += [(place(t), "corner") for t in itertools.product((0.0, 1.0), repeat=len(free))]
    if points_per_axis > 2:
        levels = np.linspace(0.0, 1.0, points_per_axis)
        for t in itertools.product(levels, repeat=len(free)):
            t = np.asarray(t)
            if not (np.all((t == 0) | (t == 1)) or np.all(t == 0.5)):
                out.append((place(t), "grid"))
    return out


def _pattern_search(ev: _Evaluator, lo, hi, start, value, step: float, min_step: float,
                    max_evaluations: int):
    """Coordinate pattern search for the largest norm from ``start``: ``(point, value, w, moved)``.

    Each free coordinate is moved by ``+- step`` of its range (clipped to the box) and the first
    improvement is kept; when no move improves, the step is halved, down to ``min_step``. An
    unstable point ends the search (``value`` inf).
    """
    free = np.flatnonzero(hi > lo)
    best, best_w, moved, spent = start.copy(), np.nan, False, 0
    while step >= min_step and spent < max_evaluations and math.isfinite(value):
        improved = False
        for i, sign in itertools.product(free, (1.0, -1.0)):
            trial = best.copy()
            trial[i] = np.clip(trial[i] + sign * step * (hi[i] - lo[i]), lo[i], hi[i])
            if trial[i] == best[i]:
                continue
            g, w = ev.norm(trial)
            spent += 1
            if g > value * (1 + 1e-9):
                best, value, best_w, moved, improved = trial, g, w, True, True
                break
            if spent >= max_evaluations:
                break
        if not improved:
            step *= 0.5
    return best, value, best_w, moved


def frozen_bound(lft: LFT, uncertainties: Mapping[str, SLTV | NormBounded], performance: L2Gain | None = None,
                 *, signals: Sequence[BandedWhite] = (), points_per_axis: int = 3, max_points: int = MAX_POINTS,
                 local_search: bool = True, max_local_evaluations: int = 200, screen_grid: int = SCREEN_GRID) -> FrozenBound:
    """The worst frozen-parameter H-inf norm of ``lft`` over the box of its SLTV descriptions.

    Parameters
    ----------
    lft : lftgym.LFT
        Discrete-time LFT (the one :func:`pipeline.iqc.analyze` is given).
    uncertainties : mapping of block name to SLTV or NormBounded
        The descriptions of :func:`pipeline.iqc.analyze`: the SLTV bounds make the box (the rate
        bounds do not matter: a frozen parameter is admissible for all), norm-bounded blocks are
        held at 0.
    performance : L2Gain, optional
        The channel (default: all inputs to all outputs).
    signals : sequence of BandedWhite
        The signal IQCs of the analysis: on their channels only band-white signals are admitted
        (the value of a frozen point is then the one of :class:`_Evaluator`).
    points_per_axis : int
        Grid levels per free parameter (3: the ends and the centre; 2: corners only).
    max_points : int
        Largest grid (and number of corners) allowed.
    local_search : bool
        Run the pattern search (steps from 1/4 to 1/256 of each range) from the worst grid point.
    max_local_evaluations : int
        Most frozen systems the pattern search evaluates.
    screen_grid : int
        Uniform frequencies of the sweep of each candidate (:data:`SCREEN_GRID`).

    Returns
    -------
    FrozenBound
    """
    if isinstance(points_per_axis, bool) or int(points_per_axis) != points_per_axis or points_per_axis < 2:
        raise ConfigError(f"points_per_axis must be an integer >= 2, got {points_per_axis!r}")
    if lft.dt is None:
        raise ConfigError("frozen_bound needs a discrete-time LFT (dt set); discretise it first")
    t0 = time.perf_counter()
    lo, hi = box(lft, uncertainties)
    ev = _Evaluator(lft, performance, signals, screen_grid)
    names = lft.block_names
    cands = _candidates(lo, hi, int(points_per_axis), max_points)
    points = np.array([p for p, _ in cands]).reshape(len(cands), len(names))
    radii = ev.radii(points)

    def result(point, gamma, w, how, radius):
        return FrozenBound(float(gamma), {n: float(v) for n, v in zip(names, point)}, float(w), how,
                           math.isfinite(gamma), float(radius), ev.count, ev.unstable + n_unstable,
                           time.perf_counter() - t0)

    n_unstable = int(np.sum(radii >= 1.0))
    if n_unstable:
        k = int(np.argmax(radii))
        ev.count = len(points)
        return result(points[k], math.inf, math.nan, cands[k][1], radii[k])
    values = [ev.norm(p) for p in points]
    k = int(np.argmax([g for g, _ in values]))
    best, (value, w), how = points[k], values[k], cands[k][1]
    if local_search:
        found, v, wl, moved = _pattern_search(ev, lo, hi, best, value, 0.25, 1.0 / 256,
                                              max_local_evaluations)
        if moved or not math.isfinite(v):
            best, value, w, how = found, v, wl, "local search"
    if math.isfinite(value):
        value, w = ev.norm(best, full=True)
    return result(best, value, w, how, ev.radii(best[None])[0])
