"""The H-infinity norm of a discrete system by a frequency sweep on the unit circle.

Independent of any LMI or Riccati equation: the check that the synthesis
(:mod:`lftgym.control.riccati`) and the LMI cross-checks (:mod:`lftgym.control.lmi`) are held to.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from lftgym.errors import ShapeError
from lftgym.statespace import StateSpace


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
