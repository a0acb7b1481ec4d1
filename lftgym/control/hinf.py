"""Discrete-time H-infinity analysis and state-feedback synthesis by LMIs (bounded real lemma).

The plant is a discrete :class:`~lftgym.statespace.StateSpace` whose inputs are split into
exogenous inputs ``w`` (the first ``nw``) and controls ``u`` (the last ``nu``) and whose outputs
are the performance outputs ``z``::

    x(k+1) = A x(k) + B1 w(k) + B2 u(k)
    z(k)   = C1 x(k) + D11 w(k) + D12 u(k)

State feedback ``u = K x`` gives the closed loop ``(A + B2 K, B1, C1 + D12 K, D11)``. By the
discrete bounded real lemma, its H-infinity norm is below ``gamma`` and it is Schur stable iff
some ``Q > 0`` satisfies (with ``Y = K Q``)::

    [ -Q          A Q + B2 Y   B1     0               ]
    [ (.)^T       -Q           0      (C1 Q + D12 Y)^T ]   < 0,
    [ B1^T        0            -g I   D11^T           ]
    [ 0           C1 Q + D12 Y D11    -g I            ]

an LMI in ``(Q, Y, g)``. Minimising ``g`` gives the optimal level; the optimal gains tend to be
large, so a second solve fixes ``g`` a little above the optimum and minimises a bound on the
gain (``K Q K^T <= t I``). Every reported level is re-certified from the returned ``Q`` and ``K``
by the eigenvalues of the assembled matrix, not taken from the solver.

References
----------
P. Gahinet, P. Apkarian, "A linear matrix inequality approach to H-infinity control",
Int. J. Robust Nonlinear Control 4 (1994) 421-448 (the discrete-time bounded real lemma used
there, written here for the inverse Lyapunov matrix ``Q``, which makes state feedback linear).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from lftgym.errors import ConfigError, ShapeError, SynthesisError
from lftgym.statespace import StateSpace

_OK = ("optimal", "optimal_inaccurate")


def hinf_norm(system: StateSpace, *, n_grid: int = 2000, refine: int = 5) -> tuple[float, float]:
    """H-infinity norm of a stable discrete system by a frequency sweep on the unit circle.

    The sweep runs on a well-conditioned realisation of the same transfer function
    (:func:`well_conditioned`), so that neither the state coordinates nor the units of the
    inputs and outputs change its rounding. The grid is ``n_grid`` uniform frequencies in
    ``[0, pi]`` plus, around every pole with ``|p| > 0.5``, 49 frequencies log-spaced from 1e-3 to
    30 bandwidths ``1 - |p|`` either side of its angle, where a lightly damped mode has its peak;
    the ``refine`` largest local maxima are then refined by a bounded scalar search (Brent) between
    their grid neighbours. The result is the largest singular value found, a lower bound on the
    true norm that converges to it; it is independent of any LMI.

    Returns
    -------
    (norm, frequency) : the largest singular value found and its frequency in rad/sample.
    """
    if system.dt is None:
        raise ShapeError("hinf_norm needs a discrete system; call discretize(dt) first")
    if not system.is_stable():
        raise ShapeError("the H-infinity norm of an unstable system is infinite; stabilise it first")
    ss = well_conditioned(system)
    grid = _sweep_grid(ss, n_grid)
    sig = _sigma_max(ss, grid)
    best, best_w = float(sig.max()), float(grid[np.argmax(sig)])
    for i in _local_maxima(sig, refine):
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        res = minimize_scalar(lambda w: -_sigma_max(ss, np.array([w]))[0], bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-14})
        if -res.fun > best:
            best, best_w = float(-res.fun), float(res.x)
    return best, best_w


def well_conditioned(system: StateSpace) -> StateSpace:
    """The same transfer function in the input-normal state coordinates of :func:`input_normal`."""
    if system.n == 0:
        return system
    d, T = input_normal(system.A, system.B)
    A, B, C = system.A * d[None, :] / d[:, None], system.B / d[:, None], system.C * d[None, :]
    return StateSpace(np.linalg.solve(T, A @ T), np.linalg.solve(T, B), C @ T, system.D, system.dt)


_GRAMIAN_FLOOR = 1e-12


def input_normal(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d, T)`` such that ``x = diag(d) T xs`` puts a Schur-stable ``(A, B)`` in input-normal form.

    ``d`` is an exact diagonal balancing of ``A`` (powers of two,
    :func:`scipy.linalg.matrix_balance`; apply it first, exactly, as ``A d / d'``), then the
    controllability Gramian ``Wc = U diag(s) U'`` of the balanced pair gives
    ``T = U diag(sqrt(s))``, so that the Gramian becomes ``I``: a change of state coordinates
    changes ``Wc`` by congruence, and ``T`` absorbs it (up to an orthogonal factor). Directions the
    inputs do not reach (``s`` below ``1e-12 max s``) keep ``sqrt(1e-12 max s)``: ``T`` stays
    invertible, so the new realisation is exact however ``Wc`` is rounded; only its conditioning
    depends on that.
    """
    _, (d, _) = sla.matrix_balance(A, permute=False, separate=True)
    A1, B1 = A * d[None, :] / d[:, None], B / d[:, None]
    size = np.abs(B1).max() if B1.size else 0.0
    if not (np.isfinite(size) and size > 0):
        return d, np.eye(len(d))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sla.LinAlgWarning)
        Wc = sla.solve_discrete_lyapunov(A1, (B1 / size) @ (B1 / size).T)
    s, U = np.linalg.eigh(0.5 * (Wc + Wc.T))
    if not (np.isfinite(s).all() and s.max() > 0):
        return d, np.eye(len(d))
    return d, U * np.sqrt(np.maximum(s, _GRAMIAN_FLOOR * s.max()))


def _sweep_grid(system: StateSpace, n_grid: int) -> np.ndarray:
    poles = system.poles[np.abs(system.poles) > 0.5] if system.n else np.zeros(0)
    offsets = np.concatenate([[0.0], np.geomspace(1e-3, 30.0, 24)])
    near = [np.abs(np.angle(p)) + (1.0 - abs(p)) * np.concatenate([-offsets, offsets]) for p in poles]
    return np.unique(np.clip(np.concatenate([np.linspace(0.0, np.pi, n_grid), *near]), 0.0, np.pi))


def _local_maxima(sig: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` largest local maxima of ``sig`` (the ends count as candidates)."""
    inner = np.flatnonzero((sig[1:-1] >= sig[:-2]) & (sig[1:-1] >= sig[2:])) + 1
    cands = np.unique(np.concatenate([[0, len(sig) - 1], inner]))
    return cands[np.argsort(sig[cands])[::-1][:count]]


def _sigma_max(system: StateSpace, w: np.ndarray) -> np.ndarray:
    z = np.exp(1j * w)
    n = system.n
    g = np.broadcast_to(system.D.astype(complex), (w.size,) + system.D.shape)
    if n:
        lhs = z[:, None, None] * np.eye(n) - system.A
        g = g + system.C @ np.linalg.solve(lhs, np.broadcast_to(system.B, (w.size,) + system.B.shape))
    return np.linalg.svd(g, compute_uv=False)[:, 0]


def _check_discrete(system: StateSpace, what: str) -> None:
    if not isinstance(system, StateSpace):
        raise ShapeError(f"{what} must be a StateSpace, got {type(system).__name__}")
    if system.dt is None:
        raise ShapeError(f"{what} must be discrete (dt set); call discretize(dt) first")


def _brl_matrix(AQ, B, CQ, D, Q, gamma):
    """The bounded-real-lemma matrix above from ``A Q``, ``B``, ``C Q``, ``D`` (numpy or cvxpy).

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


def _certify(A, B, C, D, Q, gamma_hint: float) -> float:
    """Smallest gamma (to 1e-9 relative) for which the assembled BRL matrix at Q is negative definite.

    Raises :class:`SynthesisError` if no gamma works, i.e. Q is not a Lyapunov certificate.
    """
    Q = 0.5 * (Q + Q.T)
    if np.linalg.eigvalsh(Q).min() <= 0:
        raise SynthesisError("the solver returned a Lyapunov matrix that is not positive definite")

    def ok(g: float) -> bool:
        return bool(np.linalg.eigvalsh(_brl_matrix(A @ Q, B, C @ Q, D, Q, g)).max() < 0)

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
    _check_discrete(system, "system")
    if not system.is_stable():
        raise ShapeError("the system is not Schur stable, so no finite H-infinity level exists")
    A, B, C, D = system.A, system.B, system.C, system.D
    Q = cp.Variable((system.n, system.n), symmetric=True)
    g = cp.Variable()
    eps = 1e-9
    size = 2 * system.n + system.nu + system.ny
    cons = [Q >> eps * np.eye(system.n), g <= gamma_max,
            _brl_matrix(A @ Q, B, C @ Q, D, Q, g) << -eps * np.eye(size)]
    prob = cp.Problem(cp.Minimize(g), cons)
    _solve(prob, solver, "bounded real lemma analysis")
    return _certify(A, B, C, D, Q.value, float(g.value))


def _solve(prob: cp.Problem, solver: str, what: str) -> None:
    try:
        prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        raise SynthesisError(f"{what}: solver {solver} failed ({exc}); try solver='SCS'") from exc
    if prob.status not in _OK:
        raise SynthesisError(f"{what} is not solved: solver {solver} returned status "
                             f"{prob.status!r} (infeasible: no certificate within the constraints exists; for "
                             "synthesis check stabilisability, weights, gamma_max and pole_radius)")


@dataclass(frozen=True)
class _Partition:
    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D11: np.ndarray
    D12: np.ndarray


class HinfStateFeedback:
    """Discrete-time H-infinity state-feedback synthesis ``u = K x`` by LMIs.

    Parameters
    ----------
    gamma_margin : float
        The second (gain-minimising) solve fixes the level at ``(1 + gamma_margin)`` times the
        optimum. ``0`` skips the second solve and returns the optimal-level gain.
    gamma_max : float
        Upper bound on the level (part of the LMIs; it keeps the SDP bounded, so an infeasible
        problem is reported as ``infeasible`` instead of a numerical failure).
    pole_radius : float, optional
        If given, additionally constrain ``(A + B2 K) Q (A + B2 K)^T <= r^2 Q``, which places every
        closed-loop pole in the disc of radius ``r`` (a D-stability region).
    solver : str
        cvxpy solver name (``"CLARABEL"`` or ``"SCS"``).

    Attributes
    ----------
    K_ : array (nu, n)
        The gain.
    gamma_opt_ : float
        Optimal level of the first solve (as the solver returned it).
    gamma_ : float
        Level certified for the returned gain from the assembled LMI at the returned ``Q``.
    Q_ : array (n, n)
        Inverse Lyapunov matrix.
    closed_loop_ : StateSpace
        ``(A + B2 K, B1, C1 + D12 K, D11)``.

    References
    ----------
    Gahinet & Apkarian (1994); the paper (Sinha, Muniraj, Farhood) designs its UAS controller
    "following the procedure outlined in" that reference.
    """

    def __init__(self, *, gamma_margin: float = 0.05, gamma_max: float = 1e6,
                 pole_radius: float | None = None, solver: str = "CLARABEL") -> None:
        if not gamma_margin >= 0:
            raise ConfigError(f"gamma_margin must be >= 0, got {gamma_margin}")
        if not gamma_max > 0:
            raise ConfigError(f"gamma_max must be positive, got {gamma_max}")
        if pole_radius is not None and not 0 < pole_radius <= 1:
            raise ConfigError(f"pole_radius must lie in (0, 1], got {pole_radius}")
        self.gamma_margin = float(gamma_margin)
        self.gamma_max = float(gamma_max)
        self.pole_radius = pole_radius
        self.solver = solver

    @staticmethod
    def _partition(plant: StateSpace, n_control: int) -> _Partition:
        _check_discrete(plant, "plant")
        if not 0 < n_control < plant.nu:
            raise ShapeError(f"n_control must lie in 1..{plant.nu - 1} (the plant has {plant.nu} "
                             f"inputs, exogenous first), got {n_control}")
        nw = plant.nu - n_control
        return _Partition(plant.A, plant.B[:, :nw], plant.B[:, nw:], plant.C,
                          plant.D[:, :nw], plant.D[:, nw:])

    def fit(self, plant: StateSpace, n_control: int) -> HinfStateFeedback:
        """Synthesise the gain for ``plant`` whose last ``n_control`` inputs are the controls."""
        p = self._partition(plant, n_control)
        n, nw, nz = p.A.shape[0], p.B1.shape[1], p.C1.shape[0]
        size = 2 * n + nw + nz
        eps = 1e-9
        Q = cp.Variable((n, n), symmetric=True)
        Y = cp.Variable((n_control, n))
        g = cp.Variable()
        Acl = p.A @ Q + p.B2 @ Y           # (A + B2 K) Q
        Ccl = p.C1 @ Q + p.D12 @ Y         # (C1 + D12 K) Q
        cons = [Q >> eps * np.eye(n), g <= self.gamma_max,
                _brl_matrix(Acl, p.B1, Ccl, p.D11, Q, g) << -eps * np.eye(size)]
        if self.pole_radius is not None:
            r = self.pole_radius
            disc = cp.bmat([[-r * Q, Acl], [Acl.T, -r * Q]])
            cons.append(0.5 * (disc + disc.T) << -eps * np.eye(2 * n))
        prob = cp.Problem(cp.Minimize(g), cons)
        _solve(prob, self.solver, "H-infinity state-feedback synthesis")
        self.gamma_opt_ = float(g.value)
        if self.gamma_margin > 0:
            t = cp.Variable()
            gain = cp.bmat([[t * np.eye(n_control), Y], [Y.T, Q]])
            level = (1.0 + self.gamma_margin) * self.gamma_opt_
            prob2 = cp.Problem(cp.Minimize(t), cons + [g == level, 0.5 * (gain + gain.T) >> 0])
            _solve(prob2, self.solver, "H-infinity gain minimisation at fixed level")
        Qv = 0.5 * (Q.value + Q.value.T)
        K = np.linalg.solve(Qv, Y.value.T).T
        Acl_v, Ccl_v = p.A + p.B2 @ K, p.C1 + p.D12 @ K
        self.K_ = K
        self.Q_ = Qv
        self.gamma_ = _certify(Acl_v, p.B1, Ccl_v, p.D11, Qv, float(g.value))
        self.closed_loop_ = StateSpace(Acl_v, p.B1, Ccl_v, p.D11, plant.dt)
        if not self.closed_loop_.is_stable():
            radius = float(np.abs(self.closed_loop_.poles).max())
            raise SynthesisError(f"the synthesised closed loop is not Schur stable (spectral radius "
                                 f"{radius:.6f}); the solution is inaccurate, rescale the plant")
        return self
