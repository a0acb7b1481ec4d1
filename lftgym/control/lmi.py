"""Discrete bounded-real-lemma LMIs (cvxpy): H-infinity analysis and the optimal state-feedback level.

A discrete system ``(A, B, C, D)`` is Schur stable with H-infinity norm below ``gamma`` iff some
``Q > 0`` makes the bounded-real matrix (:func:`brl_matrix`) negative definite::

    [ -Q      A Q    B       0     ]
    [ (.)^T   -Q     0       Q C^T ]   < 0.
    [ B^T     0      -g I    D^T   ]
    [ 0       C Q    D       -g I  ]

For state feedback ``u = K x`` the loop's ``A Q`` and ``C Q`` are ``A Q + B2 Y`` and
``C1 Q + D12 Y`` with ``Y = K Q``: an LMI in ``(Q, Y, g)`` whose minimum is the optimal level.
These SDPs are the independent cross-checks of :func:`~lftgym.control.hinf.hinf_norm` and of the
Riccati synthesis (:mod:`lftgym.control.riccati`) on small problems: a solve that the solver
reports inaccurate is refused (:class:`SynthesisError` naming the status), and every returned
level is re-certified from the solver's ``Q`` by the eigenvalues of the assembled matrix.

References
----------
P. Gahinet, P. Apkarian, "A linear matrix inequality approach to H-infinity control",
Int. J. Robust Nonlinear Control 4 (1994) 421-448 (the discrete bounded real lemma, written here
for the inverse Lyapunov matrix ``Q``, which makes state feedback linear).
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np

from lftgym.control.plant import FeedbackPlant, check_discrete
from lftgym.errors import ShapeError, SynthesisError
from lftgym.statespace import StateSpace

_EPS = 1e-9           # strictness of the LMIs (Q >= eps I, matrix <= -eps I)


def brl_matrix(AQ, B, CQ, D, Q, gamma):
    """The bounded-real matrix above from ``A Q``, ``B``, ``C Q``, ``D`` (numpy or cvxpy).

    For cvxpy expressions the symmetric part is returned, as cvxpy's PSD constraints expect.
    """
    n, m, p = AQ.shape[0], B.shape[1], CQ.shape[0]
    z = np.zeros
    blocks = [[-Q, AQ, B, z((n, p))],
              [AQ.T, -Q, z((n, m)), CQ.T],
              [B.T, z((m, n)), -gamma * np.eye(m), D.T],
              [z((p, n)), CQ, D, -gamma * np.eye(p)]]
    if isinstance(Q, cp.Expression):
        mat = cp.bmat(blocks)
        return 0.5 * (mat + mat.T)
    return np.block(blocks)


def certify_level(A, B, C, D, Q, gamma_hint: float) -> float:
    """Smallest gamma (to 1e-9 relative) for which :func:`brl_matrix` at ``Q`` is negative definite.

    Raises :class:`SynthesisError` if no gamma works, i.e. ``Q`` is not a Lyapunov certificate.
    """
    Q = 0.5 * (Q + Q.T)
    if np.linalg.eigvalsh(Q).min() <= 0:
        raise SynthesisError("the solver returned a Lyapunov matrix that is not positive definite")

    def ok(g: float) -> bool:
        return bool(np.linalg.eigvalsh(brl_matrix(A @ Q, B, C @ Q, D, Q, g)).max() < 0)

    hi = max(gamma_hint, 1e-12)
    for _ in range(60):
        if ok(hi):
            break
        hi *= 1.5
    else:
        raise SynthesisError("the returned Lyapunov matrix certifies no finite H-infinity level; "
                             "the solution is inaccurate (try another solver or rescale the plant)")
    lo = 0.0
    while hi - lo > 1e-9 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def bounded_real_gamma(system: StateSpace, *, solver: str = "CLARABEL", gamma_max: float = 1e6) -> float:
    """Smallest H-infinity level certified by the discrete bounded real lemma (an SDP).

    The analysis LMI is the synthesis LMI with ``K = 0``; its optimum equals the H-infinity norm
    of a stable system (up to solver accuracy), and the returned value is re-certified from the
    solver's Lyapunov matrix. A level above ``gamma_max`` raises :class:`SynthesisError`
    (status ``infeasible``); an unstable system raises :class:`ShapeError` before any solve.
    """
    check_discrete(system, "system")
    if not system.is_stable():
        raise ShapeError("the system is not Schur stable, so no finite H-infinity level exists")
    A, B, C, D = system.A, system.B, system.C, system.D
    Q = cp.Variable((system.n, system.n), symmetric=True)
    g = cp.Variable()
    size = 2 * system.n + system.nu + system.ny
    cons = [Q >> _EPS * np.eye(system.n), g <= gamma_max,
            brl_matrix(A @ Q, B, C @ Q, D, Q, g) << -_EPS * np.eye(size)]
    _solve(cp.Problem(cp.Minimize(g), cons), solver, "bounded real lemma analysis")
    return certify_level(A, B, C, D, Q.value, float(g.value))


def lmi_optimal_level(plant: StateSpace, n_control: int, *, solver: str = "CLARABEL",
                      gamma_max: float = 1e6) -> float:
    """The optimal H-infinity state-feedback level by the synthesis LMI, re-certified.

    The plant's last ``n_control`` inputs are the controls (:class:`FeedbackPlant`). Minimises
    ``g`` over ``(Q, Y, g)``, then certifies the level that the returned gain ``K = Y Q^-1``
    reaches with the returned ``Q`` (:func:`certify_level`): an upper bound on the optimum, above
    it by the solver's accuracy.
    """
    p = FeedbackPlant.split(plant, n_control)
    n, nw, nz = p.A.shape[0], p.n_disturbance, p.C1.shape[0]
    Q = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n_control, n))
    g = cp.Variable()
    cons = [Q >> _EPS * np.eye(n), g <= gamma_max,
            brl_matrix(p.A @ Q + p.B2 @ Y, p.B1, p.C1 @ Q + p.D12 @ Y, p.D11, Q, g)
            << -_EPS * np.eye(2 * n + nw + nz)]
    _solve(cp.Problem(cp.Minimize(g), cons), solver, "H-infinity state-feedback LMI")
    Qv = 0.5 * (Q.value + Q.value.T)
    K = np.linalg.solve(Qv, Y.value.T).T
    loop = p.closed_loop(K, plant.dt)
    return certify_level(loop.A, loop.B, loop.C, loop.D, Qv, float(g.value))


def _solve(prob: cp.Problem, solver: str, what: str) -> None:
    """Solve; anything but status ``optimal`` (``optimal_inaccurate`` included) raises."""
    try:
        with warnings.catch_warnings():       # cvxpy warns of an inaccurate solve: it raises below
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        raise SynthesisError(f"{what}: solver {solver} failed ({exc}); try solver='SCS'") from exc
    if prob.status != "optimal":
        raise SynthesisError(f"{what} is not solved: solver {solver} returned status {prob.status!r} "
                             "(infeasible: no certificate within the constraints exists, check "
                             "stabilisability, the weights and gamma_max; inaccurate: rescale the "
                             "plant or try another solver)")
