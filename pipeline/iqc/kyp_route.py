"""The KYP route of the analysis: one SDP with a storage matrix, solved by cvxpy, its point checked
by the eigenvalues of the assembled LMI (re-solved with a larger margin where it fails)."""

from __future__ import annotations

import math
import time

import cvxpy as cp

from pipeline.iqc.assembly import numeric_terms_and_problems
from pipeline.iqc.kyp import kyp_problem, lmi, max_eig, quadratic_form
from pipeline.iqc.result import IQCResult, failure_status, finish_result
from pipeline.iqc.sdp import n_variables, solve_cvxpy
from pipeline.iqc.whole_circle import BACKOFF


def run_kyp(aug, mults, terms, cons, solver, options, eps, verbose, t0, base) -> IQCResult:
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
        status, ts, msg = solve_cvxpy(problem, solver, options if attempt == 0 else
                                      {**(options or {}), "warm_start": True}, verbose)
        t_solve += ts
        if attempt == 0:
            t_build += getattr(problem, "compilation_time", 0.0) or 0.0
        if g.value is None:
            return finish_result(n_variables(problem), aug, failure_status(status), msg, t_build, t_solve, base)
        t1 = time.perf_counter()
        gamma2 = float(g.value)
        num_terms, problems = numeric_terms_and_problems(mults, aug)
        Pv = P.value if aug.nX else P
        verified_g, backoff, lam = None, None, None
        for t in BACKOFF if not problems else ():
            g_try = gamma2 * (1 + t) + t
            lam = max_eig(lmi(aug, Pv, quadratic_form(num_terms, Fy, Fd, g_try, 0.0)))
            if lam < 0:
                verified_g, backoff = g_try, t
                break
        t_verify += time.perf_counter() - t1
        if verified_g is not None or problems:
            break
    res = finish_result(n_variables(problem), aug, "verified" if verified_g is not None else "unverified", "",
                        t_build, t_solve, base, gamma_solver=math.sqrt(max(gamma2, 0.0)), max_eig=lam,
                        multipliers={m.name: m.found() for m in mults})
    res.solver_status, res.verify_time = status, t_verify
    if verified_g is not None:
        res.gamma, res.verified, res.backoff = math.sqrt(verified_g), True, backoff
        res.message = f"margin eps = {margin.value:g}" + (" (re-solved)" if attempt else "")
    else:
        res.message = "; ".join(problems) or f"LMI at the returned point has eigenvalue {lam:.3e} >= 0"
    return res
