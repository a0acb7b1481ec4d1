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
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np

from lftgym.errors import ConfigError, ShapeError
from lftgym.lft import LFT
from lftgym.statespace import StateSpace
from pipeline.iqc import ipm
from pipeline.iqc import frequency as fd
from pipeline.iqc.hinf import hinf_norm
from pipeline.iqc.kyp import Augmented, PlantSignals, kyp_problem, lmi, max_eig, quadratic_form
from pipeline.iqc.multipliers import (BandedWhiteMultiplier, NormBoundedMultiplier,
                                      SLTVMultiplier)
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded

IPM = "IPM"
"""The structure-exploiting interior-point method of :mod:`pipeline.iqc.ipm` (frequency route)."""
_SOLVER_DEFAULTS = {"SCS": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000}}
_BACKOFF = (0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3)
"""Back-offs ``t`` (verified ``gamma2 (1 + t) + t``) tried at the end of every round of the frequency route."""
BACKOFF_LIMIT = _BACKOFF[-1]
"""The largest back-off of a round's check: a gamma verified with a larger one is looser than its grid solution."""
_WIDE_BACKOFF = tuple(float(t) for t in np.geomspace(2e-3, 1.0, 28))
"""Back-offs tried once the refinement has ended unverified (up to ``2 gamma2 + 1``, in steps of 26 %)."""


@dataclass
class IQCResult:
    """Outcome of :func:`analyze`.

    Attributes
    ----------
    gamma : float or None
        The verified upper bound on the robust l2 gain; ``inf`` for an unstable nominal; None
        when nothing was verified (infeasible, solver failure, certificate check failed).
    verified : bool
        True only when the certificate was checked numerically (see the module docstring).
    status : str
        ``"verified"``, ``"unstable nominal"``, ``"infeasible"``, ``"unverified"`` or ``"solver error"``.
    solver_status : str
        cvxpy's status of the last solve.
    gamma_solver : float or None
        ``sqrt(gamma^2)`` as returned by the solver, before verification.
    max_eig : float or None
        Largest eigenvalue of the LMI at the verified point (KYP route), or of
        ``Lambda(0)`` (frequency route).
    assembly_time, solve_time, verify_time : float
        Seconds: building the problem (numpy and cvxpy compilation), the solver's own time
        (all solves), and the certificate checks.
    lmi_dim : int
        Size of the KYP LMI (augmented states plus free inputs), or of each grid LMI (free
        inputs, complex Hermitian) for the frequency route.
    n_variables : int
        Number of scalar decision variables of the (last) SDP.
    backoff : float
        The ``t`` of the verified point, ``gamma2 = gamma2_solver (1 + t) + t`` in the normalised
        gamma^2: at most :data:`BACKOFF_LIMIT` unless the refinement ended without one that
        holds (see ``grid``).
    ipm_iterations : int
        Newton iterations of the IPM over every solve of every round (frequency route with
        ``solver="IPM"``; 0 otherwise).
    multipliers : dict
        Per block or signal name, the multiplier matrices found (``D``, ``G``, ``D2``, ``G2``,
        ``X``, ``x``), made exactly feasible, of the problem with the outputs divided by
        ``output_scale`` (as is ``max_eig``).
    output_scale : float
        The factor the performance outputs were divided by before solving
        (:func:`performance_scale`); ``gamma`` and ``gamma_solver`` are in the original units.
    """

    gamma: float | None
    verified: bool
    status: str
    solver: str
    method: str
    solver_status: str = ""
    gamma_solver: float | None = None
    max_eig: float | None = None
    assembly_time: float = 0.0
    solve_time: float = 0.0
    verify_time: float = 0.0
    lmi_dim: int = 0
    n_variables: int = 0
    n_frequencies: int = 0
    backoff: float = 0.0
    ipm_iterations: int = 0
    multipliers: dict = field(default_factory=dict)
    message: str = ""
    output_scale: float = 1.0


def _check_solver(solver: str, method: str) -> str:
    name = str(solver).upper()
    if name == IPM:
        if method != "frequency":
            raise ConfigError(f"solver {IPM!r} (pipeline.iqc.ipm) solves the frequency route only; "
                              f"use method='frequency' or a cvxpy solver {cp.installed_solvers()}")
        return name
    if name not in cp.installed_solvers():
        raise ConfigError(f"unknown or uninstalled solver {solver!r}; installed: "
                          f"{[IPM, *cp.installed_solvers()]}")
    return name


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


def recentre(lft: LFT, centers: np.ndarray) -> dict[str, np.ndarray]:
    """Partition of G after ``vartheta = C varphi + vartheta_t``, ``C = diag(centers)``.

    ``varphi = S (G_wx x + G_ww vartheta_t + G_wu u)`` with ``S = (I - G_ww C)^{-1}``; the x and y
    rows gain ``G_rw C S G_w*``.
    """
    part = lft.partition()
    nw = lft.size
    try:
        S = np.linalg.solve(np.eye(nw) - part["ww"] * centers[None, :], np.eye(nw))
    except np.linalg.LinAlgError as exc:
        raise ShapeError("the LFT is not well posed at the centre of the SLTV bounds "
                         "(I - G_ww C is singular); check G or the bounds") from exc
    out = {}
    for c in "xwu":
        gw = part["w" + c]
        phi = S @ gw
        out["w" + c] = phi
        for r in "xy":
            out[r + c] = part[r + c] + (part[r + "w"] * centers[None, :]) @ phi
    return out


def _multipliers(lft: LFT, uncertainties: Mapping, inputs: list[int], signals: Sequence):
    unknown = sorted(set(uncertainties) - set(lft.block_names))
    if unknown:
        raise ConfigError(f"descriptions given for block(s) {unknown} that the LFT does not have; "
                          f"its blocks are {list(lft.block_names)}")
    missing = [b for b in lft.block_names if b not in uncertainties]
    if missing:
        raise ConfigError(f"no description for block(s) {missing}; give each Delta block an SLTV "
                          f"or NormBounded description")
    mults, centers, keep, start = [], np.zeros(lft.size), [], 0
    for name, r in lft.block_sizes.items():
        desc = uncertainties[name]
        chans = np.arange(start, start + r)
        if isinstance(desc, SLTV):
            centers[chans] = desc.center
            mults.append(SLTVMultiplier(name, desc, chans, chans))
            keep.extend(chans)
        elif isinstance(desc, NormBounded):
            rows, cols = desc.shape or (r, r)
            if rows > r or cols > r:
                raise ConfigError(f"block {name!r} has size {r} but NormBounded shape is {desc.shape}; "
                                  f"rows and cols must be at most the block size")
            mults.append(NormBoundedMultiplier(name, desc, chans[:cols], chans[:rows]))
            keep.extend(chans[:rows])
        else:
            raise ConfigError(f"block {name!r}: description must be SLTV or NormBounded, got {type(desc).__name__}")
        start += r
    used: set[int] = set()
    for k, sdesc in enumerate(signals):
        if not isinstance(sdesc, BandedWhite):
            raise ConfigError(f"signals[{k}] must be a BandedWhite description, got {type(sdesc).__name__}")
        bad = [c for c in sdesc.channels if c not in inputs]
        if bad:
            raise ConfigError(f"BandedWhite channel(s) {bad} are not performance inputs {inputs}")
        if used & set(sdesc.channels):
            raise ConfigError(f"input channel(s) {sorted(used & set(sdesc.channels))} have two signal IQCs")
        used |= set(sdesc.channels)
        mults.append(BandedWhiteMultiplier(f"signal{k}", sdesc, np.asarray(sdesc.channels)))
    n_q = 0
    for m in mults:
        m.q_slice = slice(n_q, n_q + m.n_q)
        n_q += m.n_q
    return mults, centers, np.asarray(keep, dtype=int), n_q


def well_posed(sig: PlantSignals, mults) -> bool:
    """Sufficient test that ``I - G_ww Delta`` is invertible for every admissible Delta.

    For a grouping of the channels into blocks ``Delta_j`` with ``||Delta_j|| <= b_j``, the
    spectral radius of ``G_ww Delta`` is at most that of ``N_ij = ||G_ww[i, j]|| b_j``, so
    ``rho(N) < 1`` suffices. Three groupings are tried: every SLTV channel alone (a superset of
    ``rho I``; it proves the nilpotent G_ww of LFTs realised from polynomial LPV models), one group
    per block, and a single group (``||G_ww diag(b)|| < 1``).
    """
    fine, coarse = [], []
    for m in mults:
        if isinstance(m, (SLTVMultiplier, NormBoundedMultiplier)):
            b = m.desc.radius if isinstance(m, SLTVMultiplier) else m.desc.beta
            r, c = list(m.phi_rows), list(sig.theta_pos[m.theta_cols])
            coarse.append((r, c, b))
            fine += ([([i], [j], b) for i, j in zip(r, c)] if isinstance(m, SLTVMultiplier)
                     else [(r, c, b)])
    if not coarse:
        return True
    gww = sig.phi(slice(None))[:, sig.nx:sig.nx + sig.n_theta]
    rows = [i for r, _, _ in coarse for i in r]
    cols = np.concatenate([c for _, c, _ in coarse])
    scale = np.concatenate([np.full(len(c), b) for _, c, b in coarse])
    if np.linalg.norm(gww[np.ix_(rows, cols)] * scale, 2) < 1.0:
        return True
    for groups in (fine, coarse):
        N = np.array([[np.linalg.norm(gww[np.ix_(ri, cj)], 2) * b for _, cj, b in groups]
                      for ri, _, _ in groups])
        if np.max(np.abs(np.linalg.eigvals(N))) < 1.0:
            return True
    return False


def _numeric(mults, aug):
    terms, problems = [], []
    if not well_posed(aug.sig, mults):
        problems.append("well-posedness of the loop (I - G_ww Delta invertible) could not be "
                        "established by the block small-gain test")
    for m in mults:
        terms += m.numeric_terms(aug, aug.sig)
        if isinstance(m, NormBoundedMultiplier):
            problems += m.check()
        if isinstance(m, BandedWhiteMultiplier) and np.any(m.weights @ m._x() < -1e-12):
            problems.append(f"{m.name}: band integral of the multiplier is negative")
    return terms, problems


def _solve(problem: cp.Problem, solver: str, options: dict | None, verbose: bool) -> tuple[str, float, str]:
    opts = dict(_SOLVER_DEFAULTS.get(solver, {}))
    opts.update(options or {})
    t0 = time.perf_counter()
    try:
        problem.solve(solver=solver, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        return "solver_error", time.perf_counter() - t0, str(exc)
    stats = problem.solver_stats
    return str(problem.status), (stats.solve_time if stats and stats.solve_time else
                                 time.perf_counter() - t0), ""


def analyze(lft: LFT, uncertainties: Mapping[str, SLTV | NormBounded], performance: L2Gain | None = None,
            solver: str = "CLARABEL", *, signals: Sequence[BandedWhite] = (), method: str = "kyp",
            eps: float = 1e-6, solver_options: dict | None = None, grid: int = 24, max_rounds: int = 8,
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

    Returns
    -------
    IQCResult

    Raises
    ------
    ConfigError
        For an unknown method or solver, a setting out of range, non-finite data or data beyond
        :data:`DATA_LIMIT`, and malformed descriptions (see :func:`assemble`).
    """
    t0 = time.perf_counter()
    if method not in ("kyp", "frequency"):
        raise ConfigError(f"method must be 'kyp' or 'frequency', got {method!r}")
    solver = _check_solver(solver, method)
    _check_settings(eps, grid, max_rounds)
    _check_data(lft, uncertainties)
    base = dict(solver=solver, method=method)
    scale = performance_scale(lft, uncertainties, performance)
    assembled = assemble(scale_outputs(lft, 1.0 / scale), uncertainties, performance, signals)
    if assembled is None:
        return IQCResult(gamma=math.inf, verified=False, status="unstable nominal", **base,
                         message="the LFT at the centre of the parameter bounds is not Schur stable")
    aug, mults, terms, cons = assembled
    if method == "kyp":
        result = _run_kyp(aug, mults, terms, cons, solver, solver_options, eps, verbose, t0, base)
    else:
        result = _run_frequency(aug, mults, terms, cons, solver, solver_options, eps, grid, max_rounds,
                                verbose, t0, base)
    unscale = lambda g: None if g is None else g * scale  # noqa: E731
    return replace(result, gamma=unscale(result.gamma), gamma_solver=unscale(result.gamma_solver),
                   output_scale=scale)


def performance_scale(lft: LFT, uncertainties: Mapping, performance: L2Gain | None = None) -> float:
    """H-inf norm of the performance channel of the nominal LFT at the centre of the bounds.

    :func:`analyze` divides the performance outputs by it, so that the SDP's gamma is near 1
    whatever the units of the outputs (on the UAS loop, 89), and multiplies gamma back: the
    scaling is exact (``||y / s|| <= g ||d||`` iff ``||y|| <= s g ||d||``) and it keeps first-order
    solvers such as SCS accurate. Returns 1 when there is no finite positive norm (unstable or
    zero nominal) or when the inputs are malformed (:func:`assemble` then says what is wrong).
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


def assemble(lft: LFT, uncertainties: Mapping, performance: L2Gain | None = None,
             signals: Sequence[BandedWhite] = ()):
    """Validate the inputs and build the augmented system, multipliers, LMI terms and constraints.

    Returns ``(aug, multipliers, terms, constraints)``, or None when the re-centred nominal is
    not Schur stable. Used by :func:`analyze`; handy to size a problem without solving it.
    """
    if lft.dt is None:
        raise ConfigError("analyze needs a discrete-time LFT (dt set); discretise it first")
    if not isinstance(uncertainties, Mapping):
        raise ConfigError("uncertainties must map block names to SLTV / NormBounded descriptions")
    inputs, outputs = (performance or L2Gain()).resolve(lft.nu, lft.ny)
    mults, centers, keep, n_q = _multipliers(lft, uncertainties, inputs, signals)
    sig = PlantSignals(recentre(lft, centers), keep, n_q, inputs, outputs)
    if sig.nx and np.max(np.abs(np.linalg.eigvals(sig.A))) >= 1.0:
        return None
    aug = Augmented(sig)
    for m in mults:
        m.register(aug, sig)
    aug.finalize()
    terms = [t for m in mults for t in m.terms(aug, sig)]
    cons = [c for m in mults for c in m.constraints()]
    return aug, mults, terms, cons


def _finish(nvar: int, aug, status, msg, t_build, t_solve, base, **extra) -> IQCResult:
    # the frequency route's LMIs are nU x nU (complex), the KYP LMI is (nX + nU) x (nX + nU)
    dim = aug.sig.nU if base["method"] == "frequency" else aug.dim
    return IQCResult(gamma=None, verified=False, status=status, solver_status=status if not msg else msg,
                     assembly_time=t_build, solve_time=t_solve, lmi_dim=dim, n_variables=nvar,
                     message=msg, **base, **extra)


def _n_variables(problem: cp.Problem) -> int:
    return sum(v.size for v in problem.variables())


def _outcome(status: str) -> str:
    return "infeasible" if status in ("infeasible", "infeasible_inaccurate") else "solver error"


def _run_kyp(aug, mults, terms, cons, solver, options, eps, verbose, t0, base) -> IQCResult:
    """Solve the KYP SDP; if the point does not verify, re-solve with a 10x and 100x margin.

    The margin is a cvxpy Parameter, so a re-solve reuses the compiled problem (and warm starts
    solvers that support it): a first-order solver such as SCS may return a point that violates
    the LMI by about its tolerance, which a larger margin absorbs.
    """
    margin = cp.Parameter(nonneg=True, value=eps, name="eps")
    P, g, lmi_con = kyp_problem(aug, terms, margin)
    problem = cp.Problem(cp.Minimize(g), [lmi_con, *cons])
    t_build, t_solve, t_verify = time.perf_counter() - t0, 0.0, 0.0
    Fy, Fd = aug.perf()
    for attempt, m in enumerate((eps, 10 * eps, 100 * eps)):
        margin.value = m
        status, ts, msg = _solve(problem, solver, options if attempt == 0 else
                                 {**(options or {}), "warm_start": True}, verbose)
        t_solve += ts
        if attempt == 0:
            t_build += getattr(problem, "compilation_time", 0.0) or 0.0
        if g.value is None:
            return _finish(_n_variables(problem), aug, _outcome(status), msg, t_build, t_solve, base)
        t1 = time.perf_counter()
        gamma2 = float(g.value)
        num_terms, problems = _numeric(mults, aug)
        Pv = P.value if aug.nX else P
        verified_g, backoff, lam = None, None, None
        for t in _BACKOFF if not problems else ():
            g_try = gamma2 * (1 + t) + t
            lam = max_eig(lmi(aug, Pv, quadratic_form(num_terms, Fy, Fd, g_try, 0.0)))
            if lam < 0:
                verified_g, backoff = g_try, t
                break
        t_verify += time.perf_counter() - t1
        if verified_g is not None or problems:
            break
    res = _finish(_n_variables(problem), aug, "verified" if verified_g is not None else "unverified", "",
                  t_build, t_solve, base, gamma_solver=math.sqrt(max(gamma2, 0.0)), max_eig=lam,
                  multipliers={m.name: m.found() for m in mults})
    res.solver_status, res.verify_time = status, t_verify
    if verified_g is not None:
        res.gamma, res.verified, res.backoff = math.sqrt(verified_g), True, backoff
        res.message = f"margin eps = {margin.value:g}" + (" (re-solved)" if attempt else "")
    else:
        res.message = "; ".join(problems) or f"LMI at the returned point has eigenvalue {lam:.3e} >= 0"
    return res


def _new_frequencies(candidates: np.ndarray, grid: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The candidates farther than ``tol`` from the grid and from each other."""
    out: list[float] = []
    for w in np.sort(candidates):
        if np.min(np.abs(grid - w)) > tol and (not out or w - out[-1] > tol):
            out.append(float(w))
    return np.asarray(out)


def _backed_off(aug: Augmented, num_terms, gamma2: float, largest: tuple | None = None,
                ladder: tuple = _BACKOFF) -> tuple[float | None, float | None, tuple]:
    """The smallest ``gamma2 (1 + t) + t``, t in ``ladder``, whose FDI holds on the whole circle.

    ``Lambda`` contains ``-gamma2 Phi^* Fd' Fd Phi``, so it only decreases as gamma2 grows: where
    the largest back-off fails, every smaller one does. The smallest back-off is checked first
    (no back-off is enough most often), then the largest (a round that needs refining costs two
    checks instead of eight), then the smallest that holds is found by bisection (three checks
    more). Returns the verified gamma2 and its ``t`` (or None, None), and ``(Q, failing, lam0)`` of
    :func:`~pipeline.iqc.frequency.fdi_holds` for it (for the largest back-off when none holds).
    Every gamma2 returned passed the check itself. ``largest``: the outcome ``(ok, (Q, failing,
    lam0))`` of the largest back-off's check when already known (a failed one is all it takes).
    """
    if largest is not None and not largest[0]:
        return None, None, largest[1]
    ok, best = _check_backoff(aug, num_terms, gamma2, ladder[0])
    if ok:
        return gamma2 * (1 + ladder[0]) + ladder[0], ladder[0], best
    ok, best = largest or _check_backoff(aug, num_terms, gamma2, ladder[-1])
    if not ok:
        return None, None, best
    lo, hi = 0, len(ladder) - 1                 # ladder[hi] holds, ladder[lo] fails
    while hi - lo > 1:
        mid = (lo + hi) // 2
        ok, out = _check_backoff(aug, num_terms, gamma2, ladder[mid])
        if ok:
            hi, best = mid, out
        else:
            lo = mid
    return gamma2 * (1 + ladder[hi]) + ladder[hi], ladder[hi], best


def _check_backoff(aug: Augmented, num_terms, gamma2: float, t: float) -> tuple[bool, tuple]:
    """The whole-circle check at ``gamma2 (1 + t) + t``: ``(holds, (Q, failing, lam0))``."""
    Q = fd.numeric_Q(aug, num_terms, gamma2 * (1 + t) + t, 0.0)
    ok, failing, lam0 = fd.fdi_holds(aug, Q)
    return ok, (Q, failing, lam0)


_SCREEN_GAP = 1e-3
"""Relative gap of the IPM's first stop in a round (:func:`_screened`)."""


def _screened(aug: Augmented, mults, problem: ipm.GridProblem, restart: ipm.Iterate | None,
              options: dict | None, verbose: bool) -> tuple[ipm.IPMResult, tuple | None]:
    """Solve a round's grid problem to the gap :data:`_SCREEN_GAP`, screen it, then finish it.

    A round whose multipliers fail between the grid points is refined whatever the precision of
    gamma, so the IPM stops first at a relative gap of :data:`_SCREEN_GAP` and the whole-circle
    check runs at the largest back-off. If it fails there, the round is refined at once (the
    last iterations of the IPM are spared); otherwise the IPM goes on from where it stopped to
    its own gap. Nothing is verified here: the point returned is checked by :func:`_backed_off`.
    Returns the IPM's outcome and the screen's check (None where it has to be redone: a
    different point, or the multipliers' own checks fail).
    """
    out = _solve_ipm(problem, restart, options, verbose, gap_tol=_SCREEN_GAP)
    if out.status != "optimal":
        return out, None
    num_terms, problems = _numeric(mults, aug)
    if problems:
        return out, None
    screen = _check_backoff(aug, num_terms, out.gamma2, _BACKOFF[-1])
    if not screen[0]:
        return out, screen
    tight = ipm.solve_grid(problem, verbose=verbose, start=out.last, **(options or {}))
    if tight.status != "optimal":
        problem.par.assign(out.x)              # the screened point stands (its variables back)
        return replace(out, seconds=out.seconds + tight.seconds,
                       iterations=out.iterations + tight.iterations), screen
    return replace(tight, seconds=out.seconds + tight.seconds, iterations=out.iterations + tight.iterations,
                   restart=out.restart), None


def _solve_ipm(problem: ipm.GridProblem, restart: ipm.Iterate | None, options: dict | None,
               verbose: bool, gap_tol: float | None = None) -> ipm.IPMResult:
    """Solve a grid problem from the last round's restart point; from the cold start if that fails.

    A warm start that ends other than "optimal" is not trusted to mean infeasible: the problem is
    solved again from the cold start (the seconds of both count). ``gap_tol``: the relative gap
    to stop at (None: :func:`~pipeline.iqc.ipm.solve_grid`'s own, or that of ``options``).
    """
    opts = {**(options or {}), **({} if gap_tol is None else {"gap_tol": gap_tol})}
    out = None
    if restart is not None:
        out = ipm.solve_grid(problem, verbose=verbose, start=restart.extended(problem), **opts)
        if out.status == "optimal":
            return out
    cold = ipm.solve_grid(problem, verbose=verbose, **opts)
    return replace(cold, seconds=cold.seconds + (out.seconds if out else 0.0),
                   iterations=cold.iterations + (out.iterations if out else 0))


def _run_frequency(aug, mults, terms, cons, solver, options, eps, grid, max_rounds, verbose, t0,
                   base) -> IQCResult:
    omegas = fd.initial_grid(aug, grid)
    t_build, t_solve, t_verify = time.perf_counter() - t0, 0.0, 0.0
    failing, iterations = np.zeros(0), 0
    if solver == IPM:
        t1 = time.perf_counter()
        template, restart = ipm.GridTemplate(aug, terms, cons, eps), None
        phis = np.zeros((0, aug.nX + aug.sig.nU, aug.sig.nU), dtype=complex)
        t_build += time.perf_counter() - t1
    for round_ in range(max_rounds):
        if solver == IPM:
            t1 = time.perf_counter()
            phis = np.concatenate([phis, fd.responses(aug, omegas[len(phis):])])
            grid_problem = template.problem(phis)
            t_build += time.perf_counter() - t1
            out, largest = _screened(aug, mults, grid_problem, restart, options, verbose)
            t_solve += out.seconds
            iterations += out.iterations
            status, gamma2, msg, restart = out.status, out.gamma2, out.message, out.restart
            n_var = grid_problem.n_var
        else:
            t1, largest = time.perf_counter(), None
            g, grid_cons = fd.grid_problem(aug, terms, omegas, eps)
            problem = cp.Problem(cp.Minimize(g), [*grid_cons, *cons])
            t_build += time.perf_counter() - t1
            status, ts, msg = _solve(problem, solver, options, verbose)
            t_solve += ts
            t_build += getattr(problem, "compilation_time", 0.0) or 0.0
            gamma2 = None if g.value is None else float(g.value)
            n_var = sum(v.size for v in problem.variables())
        if gamma2 is None:
            return _finish(n_var, aug, _outcome(status), msg, t_build, t_solve, base,
                           n_frequencies=len(omegas), ipm_iterations=iterations)
        t1 = time.perf_counter()
        num_terms, problems = _numeric(mults, aug)
        verified_g, lam0 = None, None
        if not problems:
            verified_g, backoff, (Q, failing, lam0) = _backed_off(aug, num_terms, gamma2, largest)
        if verified_g is not None or problems:
            t_verify += time.perf_counter() - t1
            break
        # refine where the inequality fails even at the largest back-off: where the multipliers
        # themselves, not gamma, are wrong between the grid points
        last = round_ == max_rounds - 1
        new = np.zeros(0) if last else _new_frequencies(fd.worst_frequencies(aug, Q, failing), omegas)
        t_verify += time.perf_counter() - t1
        if verbose:
            print(f"frequency route: {len(omegas)} frequencies, normalised gamma "
                  f"{math.sqrt(max(gamma2, 0.0)):.6g}, inequality fails near "
                  f"{np.round(failing, 4).tolist()}; adding {np.round(new, 4).tolist()}")
        if new.size == 0:
            break
        omegas = np.concatenate([omegas, new])       # appended: the IPM's restart point keeps its order
    widened = verified_g is None and not problems
    if widened:  # the multipliers of the last round, with a larger gamma to absorb their failures
        t1, narrow_failing = time.perf_counter(), failing
        verified_g, backoff, (Q, failing, lam0) = _backed_off(aug, num_terms, gamma2, ladder=_WIDE_BACKOFF)
        t_verify += time.perf_counter() - t1
    res = _finish(n_var, aug, "verified" if verified_g is not None else "unverified", "",
                  t_build, t_solve, base, gamma_solver=math.sqrt(max(gamma2, 0.0)), max_eig=lam0,
                  multipliers={m.name: m.found() for m in mults}, n_frequencies=len(omegas),
                  ipm_iterations=iterations)
    res.solver_status, res.verify_time = status, t_verify
    if verified_g is not None:
        res.gamma, res.verified, res.backoff = math.sqrt(verified_g), True, backoff
        if widened:
            raised = (f"{verified_g / gamma2 - 1:.2%} above" if gamma2 > 0 else
                      f"from {gamma2:.3g} to {verified_g:.3g}, normalised, above")
            res.message = (f"verified with gamma^2 raised {raised} the last round's grid solution: "
                           f"at back-offs up to {BACKOFF_LIMIT:g} its multipliers' inequality still "
                           f"failed between grid points near w = {np.round(narrow_failing, 4).tolist()} "
                           "when the refinement ended")
    else:
        res.message = "; ".join(problems) or (f"frequency-domain inequality fails near w = "
                                              f"{np.round(failing, 4).tolist()}")
    return res
