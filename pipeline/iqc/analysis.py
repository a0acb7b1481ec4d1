"""``analyze``: an upper bound on the robust l2 gain of an uncertain discrete-time LFT.

What a verified gamma means (the paper's Section V-B, robust ``D``-to-``l2`` gain): the LFT is
re-centred at the middle of every SLTV range, so the nominal ``G`` is the member ``rho = c``
(constant) of the uncertainty set, and each uncertainty set is star-shaped (``tau Delta`` is
admissible for ``tau in [0, 1]``). If the nominal is stable, every multiplier satisfies its
constraint and the LMI of :mod:`pipeline.iqc.kyp` holds strictly (equivalently, by the KYP
lemma, the frequency-domain inequality holds on the whole unit circle), the IQC theorem
(Megretski and Rantzer 1997, with the signal IQC restricting the disturbances) gives robust
stability and ``||y|| <= gamma ||d||`` for all admissible uncertainties and disturbances. The
storage matrix may therefore be indefinite. Nothing is reported as verified unless the assembled
inequality was evaluated at the returned point (multipliers made exactly feasible first) and all
its eigenvalues are negative (KYP route) or the symplectic-pencil test passed (frequency route).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from lftgym.errors import ConfigError, ShapeError
from lftgym.lft import LFT
from lftgym.statespace import StateSpace
from pipeline.iqc.assembly import assemble
from pipeline.iqc.coupled import CoupledSLTVMultiplier
from pipeline.iqc.frequency_route import run_frequency
from pipeline.iqc.hinf import hinf_norm
from pipeline.iqc.kyp_route import run_kyp
from pipeline.iqc.result import IQCResult
from pipeline.iqc.sdp import check_solver
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded

DATA_LIMIT = 1e100
"""Largest magnitude :func:`analyze` accepts in the LFT and the descriptions: the analysis squares
the data (and multiplies squares), so larger numbers overflow float64."""


def _check_settings(eps, grid, max_rounds) -> None:
    """Raise :class:`ConfigError` for a margin, grid size or round count out of range."""
    real = isinstance(eps, (int, float, np.integer, np.floating)) and not isinstance(eps, bool)
    if not (real and math.isfinite(eps) and eps >= 0):
        raise ConfigError(f"eps (the LMI margin) must be a finite number >= 0, e.g. the default 1e-6; "
                          f"got {eps!r}")
    for name, value in (("grid", grid), ("max_rounds", max_rounds)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"{name} must be a positive integer (the defaults are grid=24, "
                              f"max_rounds=8); got {value!r}")


def _check_coupling(coupled, coupled_rates) -> None:
    """Raise :class:`ConfigError` for a ``coupled`` that is neither a bool nor a list of groups of names."""
    groups_ok = (not isinstance(coupled, (bool, str)) and isinstance(coupled, Sequence)
                 and all(not isinstance(g, str) and isinstance(g, Sequence)
                         and all(isinstance(n, str) for n in g) for g in coupled))
    if not (isinstance(coupled, bool) or groups_ok):
        raise ConfigError(f"coupled must be True, False or a list of groups of SLTV block names, "
                          f"e.g. [['p', 'q'], ['phi', 'theta']]; got {coupled!r}")
    if not isinstance(coupled_rates, bool):
        raise ConfigError(f"coupled_rates must be True or False; got {coupled_rates!r}")


def _check_data(lft: LFT, uncertainties) -> None:
    """Raise :class:`ConfigError` for non-finite data or data beyond :data:`DATA_LIMIT`."""
    values = {"the LFT matrix G": np.asarray(lft.G, dtype=float)}
    for name, desc in (uncertainties.items() if isinstance(uncertainties, Mapping) else ()):
        if isinstance(desc, SLTV):
            values[f"the bounds of block {name!r}"] = np.array([*desc.bounds, desc.rate or 0.0], float)
        elif isinstance(desc, NormBounded):
            values[f"the bound beta of block {name!r}"] = np.array([desc.beta], float)
    for what, v in values.items():
        if not np.all(np.isfinite(v)):
            raise ConfigError(f"{what}: NaN or inf found; pass finite numbers")
        if v.size and np.abs(v).max() > DATA_LIMIT:
            raise ConfigError(f"{what}: magnitude {np.abs(v).max():.3g} is beyond {DATA_LIMIT:g} (the "
                              f"analysis squares the data); rescale the states, inputs, outputs or "
                              f"parameters to sensible units")


def analyze(lft: LFT, uncertainties: Mapping[str, SLTV | NormBounded], performance: L2Gain | None = None,
            solver: str = "CLARABEL", *, signals: Sequence[BandedWhite] = (), method: str = "kyp",
            eps: float = 1e-6, solver_options: dict | None = None, grid: int = 24, max_rounds: int = 8,
            coupled: bool | Sequence[Sequence[str]] = False, coupled_rates: bool = False,
            verbose: bool = False) -> IQCResult:
    """Upper bound gamma on the robust l2 gain of ``lft`` (an SDP in cvxpy, certificate checked).

    Parameters
    ----------
    lft : lftgym.LFT
        Discrete-time LFT, ``G: [x; vartheta; u] -> [x(k+1); varphi; y]`` (the paper's eq. (2)).
    uncertainties : mapping of block name to SLTV or NormBounded
        One description per Delta block of the LFT.
    performance : L2Gain, optional
        Inputs and outputs of the gain (default: all inputs to all outputs).
    solver : str
        Any installed cvxpy SDP solver (``"CLARABEL"``, ``"SCS"``, ...), or ``"IPM"``: the
        structure-exploiting interior-point method of :mod:`pipeline.iqc.ipm` (frequency route
        only; at the case-study size it verifies in under a minute where the cvxpy solvers do
        not finish, see ``benchmarks/bench_iqc.py``).
    signals : sequence of BandedWhite
        Signal IQCs on performance input channels (the robust D-to-l2 gain of the paper).
    method : {"kyp", "frequency"}
        ``"kyp"``: the KYP LMI with storage matrix P. ``"frequency"``: multipliers optimised on a
        frequency grid (``grid`` points, refined up to ``max_rounds`` times), then verified on the
        whole unit circle by the symplectic-pencil test (:mod:`pipeline.iqc.frequency`).
    eps : float
        Margin, finite and ``>= 0``: the KYP LMI is imposed as ``L + eps I <= 0`` (in the plant's
        state coordinates, so its gamma depends on them: see :mod:`pipeline.iqc.kyp`), the grid LMIs of the frequency route as ``Lambda(w_k) + eps I <= 0`` (on the
        free inputs; the outputs are normalised, so ``eps`` is relative to a nominal gain of 1).
        A larger margin holds between grid points sooner (fewer refinement rounds) at a cost of
        about ``eps / 2`` in the normalised gamma.
    grid, max_rounds : int
        Frequency route: size of the initial grid and most solves (each ``>= 1``). Each round's
        gamma is checked with back-offs up to 1e-3 on the normalised gamma^2; if the rounds end
        without one that holds, the last round's multipliers are checked with back-offs up to
        ``2 gamma^2 + 1``, and a gamma verified so says by how much it was raised (``message``).
    solver_options : dict, optional
        Passed to ``cvxpy.Problem.solve`` (or to :func:`pipeline.iqc.ipm.solve_grid`).
    coupled : bool or list of lists of block names
        Default False: per-block multipliers only (D-G scalings, and the rate-bounded
        multiplier of each SLTV block with a rate). True adds the full-block multiplier of
        :mod:`pipeline.iqc.coupled` over all SLTV blocks (``2^k`` vertex LMIs for ``k`` blocks,
        at most :data:`~pipeline.iqc.coupled.MAX_BLOCKS`); a list of groups adds one per group.
        A sum of valid multipliers, so never a larger gamma than without (up to the solver's
        accuracy), at the cost of larger solves.
    coupled_rates : bool
        With ``coupled``, also couple the increment channels of the rate-bounded blocks.

    Returns
    -------
    IQCResult

    Raises
    ------
    ConfigError
        For an unknown method or solver, a setting out of range, non-finite data or data beyond
        :data:`DATA_LIMIT`, and malformed descriptions (see :func:`pipeline.iqc.assembly.assemble`).
    """
    t0 = time.perf_counter()
    if method not in ("kyp", "frequency"):
        raise ConfigError(f"method must be 'kyp' or 'frequency', got {method!r}")
    solver = check_solver(solver, method)
    _check_settings(eps, grid, max_rounds)
    _check_data(lft, uncertainties)
    _check_coupling(coupled, coupled_rates)
    base = dict(solver=solver, method=method)
    scale = performance_scale(lft, uncertainties, performance)
    assembled = assemble(scale_outputs(lft, 1.0 / scale), uncertainties, performance, signals,
                         coupled=coupled, coupled_rates=coupled_rates)
    if assembled is None:
        return IQCResult(gamma=math.inf, verified=False, status="unstable nominal", **base,
                         message="the LFT at the centre of the parameter bounds is not Schur stable")
    aug, mults, terms, cons = assembled
    if method == "kyp":
        result = run_kyp(aug, mults, terms, cons, solver, solver_options, eps, verbose, t0, base)
    else:
        result = run_frequency(aug, mults, terms, cons, solver, solver_options, eps, grid, max_rounds,
                                verbose, t0, base)
    unscale = lambda g: None if g is None else g * scale  # noqa: E731
    coupling = tuple(m.name for m in mults if isinstance(m, CoupledSLTVMultiplier))
    return replace(result, gamma=unscale(result.gamma), gamma_solver=unscale(result.gamma_solver),
                   output_scale=scale, coupling=coupling)


def performance_scale(lft: LFT, uncertainties: Mapping, performance: L2Gain | None = None) -> float:
    """H-inf norm of the performance channel of the nominal LFT at the centre of the bounds.

    :func:`analyze` divides the performance outputs by it, so that the SDP's gamma is near 1
    whatever the units of the outputs (on the UAS loop, 89), and multiplies gamma back: the
    scaling is exact (``||y / s|| <= g ||d||`` iff ``||y|| <= s g ||d||``) and it keeps first-order
    solvers such as SCS accurate. Returns 1 when there is no finite positive norm (unstable or
    zero nominal) or when the inputs are malformed (:func:`~pipeline.iqc.assembly.assemble` then says what is wrong).
    """
    try:
        inputs, outputs = (performance or L2Gain()).resolve(lft.nu, lft.ny)
        centre = [0.5 * (uncertainties[n].bounds[0] + uncertainties[n].bounds[1])
                  if isinstance(uncertainties[n], SLTV) else 0.0 for n in lft.block_names]
        M = lft.matrices(np.array(centre, dtype=float))
    except (ConfigError, ShapeError, KeyError, TypeError, IndexError):
        return 1.0
    nx = lft.nx
    nominal = StateSpace(M[:nx, :nx], M[:nx, nx:][:, inputs], M[nx:, :nx][outputs],
                         M[nx:, nx:][np.ix_(outputs, inputs)], dt=lft.dt)
    norm, _ = hinf_norm(nominal)
    return float(norm) if np.isfinite(norm) and norm > 0 else 1.0


def scale_outputs(lft: LFT, factor: float) -> LFT:
    """The LFT with its outputs ``y`` multiplied by ``factor``."""
    if factor == 1.0:
        return lft
    G = lft.G.copy()
    G[lft.nx + lft.size:, :] *= factor
    return LFT(G, lft.nx, lft.block_sizes, lft.nu, lft.ny, dt=lft.dt)
