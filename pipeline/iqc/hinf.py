"""An independent H-infinity norm of a discrete LTI system, by frequency sweep with refinement.

Used by the tests and as a sanity check of the IQC bound with no uncertainty: it shares no code
with the SDP route.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar

from lftgym.errors import ShapeError
from lftgym.lft import LFT
from lftgym.statespace import StateSpace


def sigma_max(ss: StateSpace, omegas) -> np.ndarray:
    """Largest singular value of ``C (e^{iw} I - A)^{-1} B + D`` at each frequency."""
    omegas = np.atleast_1d(np.asarray(omegas, dtype=float))
    resp = np.broadcast_to(ss.D.astype(complex), omegas.shape + ss.D.shape).copy()
    if ss.n:
        zI_A = np.exp(1j * omegas)[:, None, None] * np.eye(ss.n) - ss.A
        resp += ss.C @ np.linalg.solve(zI_A, np.broadcast_to(ss.B, omegas.shape + ss.B.shape))
    return np.linalg.svd(resp, compute_uv=False)[:, 0]


def hinf_norm(ss: StateSpace, n_grid: int = 4000, n_refine: int = 5) -> tuple[float, float]:
    """``(||G||_inf, w_peak)`` of a stable discrete system.

    A dense grid on ``[0, pi]`` (uniform plus clustering at the pole angles) locates the peaks;
    the ``n_refine`` largest local maxima are refined by a bounded scalar search between their
    grid neighbours.
    """
    if ss.dt is None:
        raise ShapeError("hinf_norm needs a discrete system")
    if ss.n and np.max(np.abs(ss.poles)) >= 1:
        return np.inf, np.nan
    poles = ss.poles if ss.n else np.zeros(0)
    extra = [np.abs(np.angle(p)) + np.linspace(-1, 1, 41) * max(1e-6, 2 * (1 - abs(p)))
             for p in poles]
    grid = np.unique(np.clip(np.concatenate([np.linspace(0, np.pi, n_grid), *extra]), 0, np.pi))
    s = sigma_max(ss, grid)
    interior = np.flatnonzero((s[1:-1] >= s[:-2]) & (s[1:-1] >= s[2:])) + 1
    cands = np.unique(np.concatenate([[0, len(grid) - 1], interior]))
    cands = cands[np.argsort(s[cands])[::-1][:n_refine]]
    best, wbest = float(s.max()), float(grid[np.argmax(s)])
    for i in cands:
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        if hi <= lo:
            continue
        r = minimize_scalar(lambda w: -sigma_max(ss, w)[0], bounds=(lo, hi), method="bounded",
                            options={"xatol": 1e-12})
        if -r.fun > best:
            best, wbest = float(-r.fun), float(r.x)
    return best, wbest


def frozen(lft: LFT, rho) -> StateSpace:
    """The LTI system of ``lft`` at a constant parameter value ``rho`` (array in block order)."""
    M = lft.matrices(np.asarray(rho, dtype=float))
    nx = lft.nx
    return StateSpace(M[:nx, :nx], M[:nx, nx:], M[nx:, :nx], M[nx:, nx:], lft.dt if lft.dt else 1.0)
