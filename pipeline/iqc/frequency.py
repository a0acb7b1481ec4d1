"""The frequency-domain route: multipliers optimised on a frequency grid, verified exactly.

On a grid ``w_1..w_N`` the frequency-domain inequality (FDI)
``Lambda(w) = Phi(e^{iw})^* Q Phi(e^{iw}) < 0``, ``Phi(z) = [(zI - A)^{-1} B; I]``, is a small LMI
in the multiplier variables only (no storage matrix). A grid point says nothing about the
frequencies in between, so the multipliers found are then checked on the whole unit circle with
the KYP lemma's symplectic pencil (:func:`fdi_holds`): ``Lambda`` is singular at ``z = e^{iw}``
exactly when ``z`` is a generalised eigenvalue of the pencil below, so the FDI holds for all w iff
the pencil has no eigenvalue on the unit circle and ``Lambda < 0`` at one frequency. If it fails,
the frequencies where ``Lambda`` becomes singular are added to the grid and the LMIs are solved
again. By the KYP lemma (A Schur) the verified FDI is equivalent to the KYP LMI with an
indefinite storage matrix, so the two routes are equally conservative.
"""

from __future__ import annotations

import weakref

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from pipeline.iqc.kyp import Augmented, quadratic_form


def responses(aug: Augmented, omegas: np.ndarray) -> np.ndarray:
    """``Phi(e^{iw})``, shape ``(N, nX + nU, nU)``."""
    omegas = np.asarray(omegas, dtype=float)
    out = np.zeros((len(omegas), aug.dim, aug.sig.nU), dtype=complex)
    out[:, aug.nX:] = np.eye(aug.sig.nU)
    if aug.nX and len(omegas):
        for chunk in np.array_split(np.arange(len(omegas)), max(1, len(omegas) // 32)):
            pencil = np.exp(1j * omegas[chunk])[:, None, None] * np.eye(aug.nX) - aug.A
            out[chunk, :aug.nX] = np.linalg.solve(pencil, np.broadcast_to(aug.B, (len(chunk), *aug.B.shape)))
    return out


def _lambda_max(Q: np.ndarray, phis) -> np.ndarray:
    """``max eig Lambda = max eig Phi^* Q Phi`` at each response ``Phi`` of ``phis``."""
    if len(phis) == 0:
        return np.zeros(0)
    return np.linalg.eigvalsh(np.conj(np.swapaxes(phis, 1, 2)) @ Q @ phis).max(axis=1)


def pencil_eigenvalues(aug: Augmented, Q: np.ndarray) -> np.ndarray:
    """Finite generalised eigenvalues z of the pencil whose unit-circle roots make Lambda singular.

    With ``x = (zI - A)^{-1} B u`` and ``lam = (z^{-1} I - A')^{-1} (Qxx x + Qxu u)``,
    ``Lambda(z) u = 0`` on ``|z| = 1`` reads ``z x = A x + B u``,
    ``lam = z (A' lam + Qxx x + Qxu u)``, ``B' lam + Qux x + Quu u = 0``: linear in z.
    """
    n, m = aug.nX, aug.sig.nU
    A, B = aug.A, aug.B
    Qxx, Qxu, Quu = Q[:n, :n], Q[:n, n:], Q[n:, n:]
    Z = np.zeros
    M0 = np.block([[-A, Z((n, n)), -B], [Z((n, n)), -np.eye(n), Z((n, m))], [Qxu.T, B.T, Quu]])
    N0 = np.block([[np.eye(n), Z((n, n)), Z((n, m))], [Qxx, A.T, Qxu], [Z((m, n)), Z((m, n)), Z((m, m))]])
    z = sla.eig(M0, -N0, right=False)
    return z[np.isfinite(z)]


def fdi_holds(aug: Augmented, Q: np.ndarray, tol: float = 1e-7) -> tuple[bool, np.ndarray, float]:
    """Whether ``Lambda(w) < 0`` for every w, where it fails, and ``max eig Lambda(0)``.

    Returns ``(holds, failing, lam0)``: ``failing`` are the angles in ``[0, pi]`` of pencil
    eigenvalues within ``tol`` of the unit circle or, when there is none but the cross-check on a
    coarse grid and at the near-circle eigenvalues finds ``Lambda`` not negative (the pencil's
    rounding), the angles where it does so.
    """
    Q = 0.5 * (Q + Q.T)
    lam0 = float(_lambda_max(Q, responses(aug, np.array([0.0])))[0])
    if aug.nX == 0:
        return lam0 < 0, np.zeros(0), lam0
    z = pencil_eigenvalues(aug, Q)
    dist = np.abs(np.abs(z) - 1.0)
    crossings = np.unique(np.round(np.abs(np.angle(z[dist < tol])), 12))
    if lam0 >= 0 or crossings.size:
        return False, crossings, lam0
    near = np.abs(np.angle(z[dist < 1e-3]))
    checked = np.concatenate([_PROBE, near])
    lam = np.concatenate([_lambda_max(Q, _probe_responses(aug)), _lambda_max(Q, responses(aug, near))])
    return bool(lam.max() < 0), np.unique(checked[lam >= 0]), lam0


_PROBE = np.linspace(0.0, np.pi, 128)
_probe_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _probe_responses(aug: Augmented) -> np.ndarray:
    """``responses(aug, _PROBE)``, computed once per augmented system (the back-off loop reuses it)."""
    if aug not in _probe_cache:
        _probe_cache[aug] = responses(aug, _PROBE)
    return _probe_cache[aug]


def worst_frequencies(aug: Augmented, Q: np.ndarray, failing: np.ndarray, n: int = 16) -> np.ndarray:
    """Frequencies to add to the grid where the FDI fails: per failing interval, three points.

    The failing angles of :func:`fdi_holds` (crossings) bound the intervals where the FDI fails;
    each interval is sampled at ``n`` points, and where ``max eig Lambda > 0`` its worst point and
    the midpoints between it and the interval's ends are returned, with the failing angles
    themselves (one round then covers the interval instead of one point of it).
    """
    edges = np.unique(np.concatenate([[0.0, np.pi], failing]))
    ws = np.concatenate([np.linspace(lo, hi, n + 2)[1:-1] for lo, hi in zip(edges[:-1], edges[1:])])
    lam = _lambda_max(Q, responses(aug, ws)).reshape(len(edges) - 1, n)
    out = [failing]
    for (lo, hi), row, w in zip(zip(edges[:-1], edges[1:]), lam, ws.reshape(len(edges) - 1, n)):
        if row.max() > 0:
            worst = w[np.argmax(row)]
            out.append([worst, 0.5 * (lo + worst), 0.5 * (worst + hi)])
    return np.unique(np.concatenate(out))


def initial_grid(aug: Augmented, n: int) -> np.ndarray:
    """``n`` frequencies in ``[0, pi]`` and the lightly damped poles.

    Every pole with ``|p| > 0.8`` adds its angle. If some pole is slow or lightly damped
    (bandwidth ``1 - |p| < 0.05``: on the UAS sampled at 50 Hz, poles at 0.998), half of the ``n``
    points are log-spaced from half the smallest such bandwidth, where the slow modes live, and
    each such pole adds the angles one bandwidth either side, between which its peak lies;
    otherwise the ``n`` points are uniform.
    """
    poles = np.linalg.eigvals(aug.A) if aug.nX else np.zeros(0)
    damped = poles[np.abs(poles) > 0.8]
    angle, width = np.abs(np.angle(damped)), 1.0 - np.abs(damped)
    sharp = width < 0.05
    parts = [angle, angle[sharp] - width[sharp], angle[sharp] + width[sharp]]
    if np.any(sharp):
        lowest = max(1e-6, 0.5 * width[sharp].min())
        parts += [np.linspace(0.0, np.pi, n - n // 2), np.geomspace(lowest, np.pi, n // 2)]
    else:
        parts.append(np.linspace(0.0, np.pi, n))
    return np.unique(np.round(np.clip(np.concatenate(parts), 0.0, np.pi), 9))


def grid_problem(aug: Augmented, terms, omegas: np.ndarray, eps: float):
    """The grid LMIs ``Lambda(w_k) + eps I <= 0``; returns (gamma2, constraints).

    Each Hermitian ``Lambda = Lr + i Li`` is imposed through its real embedding
    ``[[Lr, -Li], [Li, Lr]] <= 0``, assembled with numpy: for ``Z = Zr + i Zi`` and real M,
    ``Z^* M Z`` embeds as ``A1' M A1 + A2' M A2`` with ``A1 = [Zr, -Zi]``, ``A2 = [Zi, Zr]``.
    """
    g = cp.Variable(nonneg=True, name="gamma2")
    Fy, Fd = aug.perf()
    cons = []
    for phi in responses(aug, omegas):
        real = bool(np.all(np.abs(phi.imag) < 1e-14))
        embed = ((lambda Z: [Z.real]) if real else
                 (lambda Z: [np.hstack([Z.real, -Z.imag]), np.hstack([Z.imag, Z.real])]))
        n = phi.shape[1] * (1 if real else 2)
        const = sum((Y.T @ Y for Y in embed(Fy @ phi)), eps * np.eye(n))
        dd = sum(Y.T @ Y for Y in embed(Fd @ phi))
        parts = [Y.T @ M @ Y for F, M in terms for Y in embed(F @ phi)]
        L = sum(parts, const) - g * dd
        # a positive scale per frequency (it does not change the constraint) helps the solvers
        scale = 1.0 / max(1.0, max((np.abs(Y).max() for F, _ in terms for Y in embed(F @ phi)),
                                   default=0.0) ** 2)
        cons.append(scale * 0.5 * (L + L.T) << 0)
    return g, cons


def numeric_Q(aug: Augmented, numeric_terms, gamma2: float, eps: float) -> np.ndarray:
    """The constant quadratic form ``Q`` at given multipliers."""
    Fy, Fd = aug.perf()
    return quadratic_form(numeric_terms, Fy, Fd, gamma2, eps)
