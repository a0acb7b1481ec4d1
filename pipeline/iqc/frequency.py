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

The check must not depend on the units of the plant. In the coordinates a plant comes in (states
of 1e-4 next to states of 1e4, B scaled by 1e4 and C by 1e-4) the pencil's unit-circle eigenvalues
were computed up to 1e-4 off the circle, and a check that trusted them accepted gammas 1 % below
the true gain (2.7 % on the plant of issue 16). :func:`fdi_holds` therefore runs on an equivalent problem in the
input-normal coordinates of :func:`pipeline.iqc.kyp.coordinates`, with ``Q`` of norm 1 (a
congruence and a positive factor change the sign of nothing), and treats every eigenvalue that
rounding could have moved off the circle as a possible crossing: ``Lambda`` is maximised around
it and around every sharp pole (see :func:`fdi_holds`). A gamma is verified only when no
crossing is found and every value computed is negative.
"""

from __future__ import annotations

import weakref

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from pipeline.iqc.kyp import Augmented, Coordinates, coordinates, quadratic_form


def responses(aug: Augmented, omegas: np.ndarray) -> np.ndarray:
    """``Phi(e^{iw})``, shape ``(N, nX + nU, nU)``."""
    return _phi(aug.A, aug.B, np.asarray(omegas, dtype=float))


def _phi(A: np.ndarray, B: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """``[(e^{iw} I - A)^{-1} B; I]`` at each frequency (in chunks of 32), shape ``(N, n + m, m)``."""
    n, m = B.shape
    out = np.zeros((len(omegas), n + m, m), dtype=complex)
    out[:, n:] = np.eye(m)
    if n and len(omegas):
        for chunk in np.array_split(np.arange(len(omegas)), max(1, len(omegas) // 32)):
            pencil = np.exp(1j * omegas[chunk])[:, None, None] * np.eye(n) - A
            out[chunk, :n] = np.linalg.solve(pencil, np.broadcast_to(B, (len(chunk), n, m)))
    return out


def _lambda_max(Q: np.ndarray, phis) -> np.ndarray:
    """``max eig Lambda = max eig Phi^* Q Phi`` at each response ``Phi`` of ``phis`` (Q real)."""
    if len(phis) == 0:
        return np.zeros(0)
    QPhi = Q @ phis.real + 1j * (Q @ phis.imag)
    return np.linalg.eigvalsh(np.conj(np.swapaxes(phis, 1, 2)) @ QPhi).max(axis=1)


def _scaled(aug: Augmented, Q: np.ndarray) -> tuple[Coordinates, np.ndarray]:
    """The coordinates of :func:`~pipeline.iqc.kyp.coordinates` and ``Q`` in them, of norm 1.

    A positive factor and a congruence change no sign of ``Lambda``, so the check below runs on
    this problem: every block of the pencil is then of order 1 whatever the plant's units.
    """
    c = coordinates(aug)
    Qs = c.form(0.5 * (Q + Q.T))
    norm = np.abs(Qs).max()
    return c, Qs / norm if np.isfinite(norm) and norm > 0 else Qs


def pencil_eigenvalues(aug: Augmented, Q: np.ndarray) -> np.ndarray:
    """Finite generalised eigenvalues z of the pencil whose unit-circle roots make Lambda singular.

    With ``x = (zI - A)^{-1} B u`` and ``lam = (z^{-1} I - A')^{-1} (Qxx x + Qxu u)``,
    ``Lambda(z) u = 0`` on ``|z| = 1`` reads ``z x = A x + B u``,
    ``lam = z (A' lam + Qxx x + Qxu u)``, ``B' lam + Qux x + Quu u = 0``: linear in z. The pencil
    is formed in the coordinates of :func:`_scaled` (its eigenvalues are those of the original
    pencil; what the coordinates change is their rounding: on the badly scaled family of
    ``tests/test_iqc_scaling.py``, the crossings come out up to 1e-4 off the circle in the
    plant's coordinates, at most 3e-11 in these).
    """
    c, Qs = _scaled(aug, Q)
    n, m = c.B.shape
    A, B = c.A, c.B
    Qxx, Qxu, Quu = Qs[:n, :n], Qs[:n, n:], Qs[n:, n:]
    Z = np.zeros
    M0 = np.block([[-A, Z((n, n)), -B], [Z((n, n)), -np.eye(n), Z((n, m))], [Qxu.T, B.T, Quu]])
    N0 = np.block([[np.eye(n), Z((n, n)), Z((n, m))], [Qxx, A.T, Qxu], [Z((m, n)), Z((m, n)), Z((m, m))]])
    z = sla.eig(M0, -N0, right=False)
    return z[np.isfinite(z)]


NEAR = 1e-2
"""Pencil eigenvalues closer than this to the unit circle get a local search of ``Lambda``."""
_ZOOM_POINTS, _ZOOM_STAGES, _FLAT = 9, 14, 1e-3


def fdi_holds(aug: Augmented, Q: np.ndarray, tol: float = 1e-7) -> tuple[bool, np.ndarray, float]:
    """Whether ``Lambda(w) < 0`` for every w, where it fails, and ``max eig Lambda(0)``.

    The test runs in the coordinates of :func:`_scaled` (input-normal states, unit input
    columns, ``Q`` of norm 1), where it sees the same problem whatever the plant's coordinates
    and units. ``Lambda`` is continuous in w, so it is negative on the whole circle iff it is at
    w = 0 and it is singular nowhere, i.e. no pencil eigenvalue lies on the circle. Numerically:

    1. an eigenvalue within ``tol`` of the circle is a crossing: the FDI fails there;
    2. an eigenvalue within :data:`NEAR` of the circle may be a rounded crossing (a pair of
       crossings around a narrow failing band is a nearly double eigenvalue, whose rounding is
       about the square root of the machine precision): ``max eig Lambda`` is maximised
       around its angle, over four times its distance from the circle, by a zooming search
       (:func:`_search`: 9 points a stage, each stage a quarter of the last, at most 14);
    3. the same search runs around every pole with ``|p| > 0.9`` (over four bandwidths), where
       ``Lambda`` has its peaks, and ``Lambda`` is evaluated on 128 uniform frequencies.

    The FDI holds only when there is no crossing and every value is negative. Returns
    ``(holds, failing, lam0)``: ``failing`` are the angles in ``[0, pi]`` of the crossings or,
    when there is none, of the points where ``max eig Lambda >= 0``; ``lam0`` is ``max eig
    Lambda(0)`` of ``Q`` itself (in its own units).
    """
    Q = 0.5 * (Q + Q.T)
    lam0 = float(_lambda_max(Q, responses(aug, np.array([0.0])))[0])
    if aug.nX == 0:
        return lam0 < 0, np.zeros(0), lam0
    c, Qs = _scaled(aug, Q)
    z = pencil_eigenvalues(aug, Q)
    dist = np.abs(np.abs(z) - 1.0)
    crossings = np.unique(np.round(np.abs(np.angle(z[dist < tol])), 12))
    if lam0 >= 0 or _lambda_max(Qs, _phi(c.A, c.B, np.zeros(1)))[0] >= 0 or crossings.size:
        return False, crossings, lam0
    w, lam = _search(c, Qs, *_windows(c, z[dist < NEAR], dist[dist < NEAR]))
    w = np.concatenate([w, _PROBE])
    lam = np.concatenate([lam, _lambda_max(Qs, _probe_responses(aug, c))])
    return bool(lam.max() < 0), np.unique(w[lam >= 0]), lam0


def _windows(c: Coordinates, z: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres and half-widths of the windows searched: near-circle eigenvalues and sharp poles."""
    poles = np.linalg.eigvals(c.A)
    sharp = poles[np.abs(poles) > 0.9]
    centre = np.abs(np.angle(np.concatenate([z, sharp])))
    half = np.clip(4.0 * np.concatenate([dist, 1.0 - np.abs(sharp)]), 1e-9, 0.1)
    keep = np.unique(np.round(np.stack([centre, half]), 12), axis=1)
    return keep[0], keep[1]


def _search(c: Coordinates, Qs: np.ndarray, centre: np.ndarray, half: np.ndarray):
    """Largest ``max eig Lambda`` in each window ``[centre - half, centre + half]`` and where.

    Each stage samples 9 points of every open window (one batch) and the next spans the best
    point's two neighbours (a quarter of the width); a window closes after 14 stages, when a
    value ``>= 0`` is found, or when its samples are negative and flat (spread below
    :data:`_FLAT` times the best): ``Lambda`` varies on the scale of the window (the distance of
    the eigenvalue or pole from the circle), so a flat negative stage has no failing band inside.
    """
    lo, hi = np.clip(centre - half, 0.0, np.pi), np.clip(centre + half, 0.0, np.pi)
    best_w, best = 0.5 * (lo + hi), np.full(len(centre), -np.inf)
    t = np.linspace(0.0, 1.0, _ZOOM_POINTS)
    open_ = np.ones(len(centre), dtype=bool)
    for _ in range(_ZOOM_STAGES):
        k = np.flatnonzero(open_)
        if not k.size:
            break
        ws = lo[k, None] + (hi - lo)[k, None] * t
        lam = _lambda_max(Qs, _phi(c.A, c.B, ws.ravel())).reshape(ws.shape)
        j = np.argmax(lam, axis=1)
        top = lam[np.arange(len(k)), j]
        better = top > best[k]
        best_w[k[better]], best[k[better]] = ws[np.arange(len(k)), j][better], top[better]
        step = (hi[k] - lo[k]) / (_ZOOM_POINTS - 1)
        lo[k], hi[k] = np.maximum(best_w[k] - step, 0.0), np.minimum(best_w[k] + step, np.pi)
        flat = (top < 0) & (np.ptp(lam, axis=1) < _FLAT * np.abs(top))
        open_[k[(top >= 0) | flat]] = False
    return best_w, best


_PROBE = np.linspace(0.0, np.pi, 128)
_probe_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _probe_responses(aug: Augmented, c: Coordinates) -> np.ndarray:
    """``_phi(c.A, c.B, _PROBE)``, computed once per augmented system (the back-off loop reuses it)."""
    if aug not in _probe_cache:
        _probe_cache[aug] = _phi(c.A, c.B, _PROBE)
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
