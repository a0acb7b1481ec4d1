"""The SDP solvers of the analysis: the project's interior-point method by name, any installed cvxpy
solver, and one cvxpy solve with its status, seconds and message."""

from __future__ import annotations

import time
import warnings

import cvxpy as cp

from lftgym.errors import ConfigError

IPM = "IPM"
"""The structure-exploiting interior-point method of :mod:`pipeline.iqc.ipm` (frequency route)."""
SOLVER_DEFAULTS = {"SCS": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20000}}


def sdp_solvers() -> list[str]:
    """The installed cvxpy solvers that take semidefinite constraints (those an IQC analysis needs)."""
    try:
        from cvxpy.reductions.solvers.defines import SOLVER_MAP_CONIC
    except ImportError:                 # another cvxpy layout: trust the installed list
        return list(cp.installed_solvers())
    return [n for n in cp.installed_solvers() if n in SOLVER_MAP_CONIC and any(
        c.__name__ in ("PSD", "SvecPSD") for c in SOLVER_MAP_CONIC[n].SUPPORTED_CONSTRAINTS)]


def check_solver(solver: str, method: str, *, key: str = "solver") -> str:
    """The solver's name in capitals; :class:`ConfigError` for an unknown one, one without
    semidefinite constraints, or IPM off the frequency route (``key`` names the setting)."""
    if not isinstance(solver, str):
        raise ConfigError(f"{key} must be a solver name, got {type(solver).__name__} {solver!r}")
    name = solver.upper()
    if name == IPM:
        if method != "frequency":
            raise ConfigError(f"{key} {IPM!r} (pipeline.iqc.ipm) solves the frequency route only; "
                              f"use method='frequency' or a cvxpy SDP solver {sdp_solvers()}")
        return name
    if name not in sdp_solvers():
        raise ConfigError(f"{key} {solver!r} is unknown or not an installed SDP solver; use {IPM!r} (the "
                          f"frequency route's interior-point method) or one of {sdp_solvers()}")
    return name


def solve_cvxpy(problem: cp.Problem, solver: str, options: dict | None, verbose: bool) -> tuple[str, float, str]:
    """Solve with :data:`SOLVER_DEFAULTS` under ``options``: ``(status, solver seconds, error message)``.

    An ``optimal_inaccurate`` status is returned as it is, without cvxpy's warning: the point a
    solver returns is only a candidate here, which the analysis verifies (back-offs and the
    whole-circle check) before it reports any gamma, and names the status in its result.
    """
    opts = dict(SOLVER_DEFAULTS.get(solver, {}))
    opts.update(options or {})
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
            problem.solve(solver=solver, verbose=verbose, **opts)
    except cp.error.SolverError as exc:
        return "solver_error", time.perf_counter() - t0, str(exc)
    stats = problem.solver_stats
    return str(problem.status), (stats.solve_time if stats and stats.solve_time else
                                 time.perf_counter() - t0), ""


def n_variables(problem: cp.Problem) -> int:
    """Scalar decision variables of a cvxpy problem."""
    return sum(v.size for v in problem.variables())
