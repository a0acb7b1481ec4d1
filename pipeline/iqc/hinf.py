"""An independent H-infinity norm of a discrete LTI system, by frequency sweep with refinement.

Used by the tests and as a sanity check of the IQC bound with no uncertainty: it shares no code
with the SDP route (the sweep is :func:`lftgym.control.hinf.hinf_norm`'s).
"""

from __future__ import annotations

import numpy as np

from lftgym.control.hinf import hinf_norm as control_hinf_norm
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
    """``(||G||_inf, w_peak)`` of a discrete system; ``(inf, nan)`` when it is not Schur stable.

    The sweep of :func:`lftgym.control.hinf.hinf_norm`: a dense grid on ``[0, pi]`` clustered
    at the pole angles, the ``n_refine`` largest local maxima refined by a bounded scalar search,
    all on a well-conditioned realisation of the same transfer function (input-normal
    coordinates), so that badly scaled states or units do not change it.
    """
    if ss.dt is None:
        raise ShapeError("hinf_norm needs a discrete system")
    if ss.n and np.max(np.abs(ss.poles)) >= 1:
        return np.inf, np.nan
    return control_hinf_norm(ss, n_grid=n_grid, refine=n_refine)


def frozen(lft: LFT, rho) -> StateSpace:
    """The LTI system of ``lft`` at a constant parameter value ``rho`` (array in block order)."""
    M = lft.matrices(np.asarray(rho, dtype=float))
    nx = lft.nx
    return StateSpace(M[:nx, :nx], M[:nx, nx:], M[nx:, :nx], M[nx:, nx:], lft.dt if lft.dt else 1.0)
