"""The frequency route of the analysis: multipliers optimised on a frequency grid, round by round,
each round's point checked on the whole unit circle at back-offs and the grid refined where the
inequality fails; the IPM screens a round at a coarse gap before it finishes it."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import cvxpy as cp
import numpy as np

from pipeline.iqc import frequency as fd
from pipeline.iqc import ipm
from pipeline.iqc.assembly import numeric_terms_and_problems
from pipeline.iqc.kyp import Augmented
from pipeline.iqc.result import IQCResult, failure_status, finish_result
from pipeline.iqc.sdp import IPM, n_variables, solve_cvxpy
from pipeline.iqc.whole_circle import BACKOFF, BACKOFF_LIMIT, WIDE_BACKOFF, backed_off, check_backoff


def _new_frequencies(candidates: np.ndarray, grid: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The candidates farther than ``tol`` from the grid and from each other."""
    out: list[float] = []
    for w in np.sort(candidates):
        if np.min(np.abs(grid - w)) > tol and (not out or w - out[-1] > tol):
            out.append(float(w))
    return np.asarray(out)


_SCREEN_GAP = 1e-3
"""Relative gap of the IPM's first stop in a round (:func:`_screened`)."""


def _screened(aug: Augmented, mults, problem: ipm.GridProblem, restart: ipm.Iterate | None,
              options: dict | None, verbose: bool) -> tuple[ipm.IPMResult, tuple | None]:
    """Solve a round's grid problem to the gap :data:`_SCREEN_GAP`, screen it, then finish it.

    A round whose multipliers fail between the grid points is refined whatever the precision of
    gamma, so the IPM stops first at a relative gap of :data:`_SCREEN_GAP` and the whole-circle
    check runs at the largest back-off. If it fails there, the round is refined at once (the
    last iterations of the IPM are spared); otherwise the IPM goes on from where it stopped to
    its own gap. Nothing is verified here: the point returned is checked by :func:`backed_off`.
    Returns the IPM's outcome and the screen's check (None where it has to be redone: a
    different point, or the multipliers' own checks fail).
    """
    out = _solve_ipm(problem, restart, options, verbose, gap_tol=_SCREEN_GAP)
    if out.status != "optimal":
        return out, None
    num_terms, problems = numeric_terms_and_problems(mults, aug)
    if problems:
        return out, None
    screen = check_backoff(aug, num_terms, out.gamma2, BACKOFF[-1])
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


def run_frequency(aug, mults, terms, cons, solver, options, eps, grid, max_rounds, verbose, t0,
                  base) -> IQCResult:
    """Solve the grid SDP round by round, refining the grid where the round's point fails between
    grid points, until a point verifies on the whole circle (or ``max_rounds``); then the last
    round's multipliers are checked with the wide back-offs (see :func:`pipeline.iqc.analysis.analyze`)."""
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
            status, ts, msg = solve_cvxpy(problem, solver, options, verbose)
            t_solve += ts
            t_build += getattr(problem, "compilation_time", 0.0) or 0.0
            gamma2 = None if g.value is None else float(g.value)
            n_var = n_variables(problem)
        if gamma2 is None:
            return finish_result(n_var, aug, failure_status(status), msg, t_build, t_solve, base,
                                 n_frequencies=len(omegas), ipm_iterations=iterations)
        t1 = time.perf_counter()
        num_terms, problems = numeric_terms_and_problems(mults, aug)
        verified_g, lam0 = None, None
        if not problems:
            verified_g, backoff, (Q, failing, lam0) = backed_off(aug, num_terms, gamma2, largest)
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
        verified_g, backoff, (Q, failing, lam0) = backed_off(aug, num_terms, gamma2, ladder=WIDE_BACKOFF)
        t_verify += time.perf_counter() - t1
    res = finish_result(n_var, aug, "verified" if verified_g is not None else "unverified", "",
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
