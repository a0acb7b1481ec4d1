"""The LFT augmented with the multipliers' basis filters, and the discrete-time KYP LMI.

Coordinates: the augmented state ``X = [x; f]`` (plant states, then every basis filter's states)
and the free inputs ``U = [vartheta; q; d]`` (the kept Delta outputs of the re-centred LFT, the
increment channels of rate-bounded blocks, the performance inputs). Every signal the
multipliers need is a constant matrix ``F`` acting on ``[X; U]``, built once with numpy.

The analysis LMI (dissipation with storage ``V(X) = X' P X``, P symmetric, indefinite allowed)::

    L = [A B]' P [A B] - [I 0]' P [I 0] + sum_i F_i' M_i F_i + Fy' Fy - gamma^2 Fd' Fd + eps I  <=  0

where ``z_i = F_i [X; U]`` and ``sum_k z_i' M_i z_i >= 0`` for every admissible uncertainty
(see :mod:`pipeline.iqc.multipliers`). The constant part ``Q = sum F' M F + ... + eps I`` is shared
with the frequency-domain route, whose inequality is ``Phi(z)^* Q Phi(z) < 0`` on the unit circle
with ``Phi(z) = [(zI - A)^{-1} B; I]``.

Coordinates. Neither the LMI's feasibility nor the FDI depends on the state coordinates, but a
numerical solver and an eigenvalue test do: a plant in physical units (states of 1e-4 and 1e4, a
lightly damped mode) makes ``[A B]`` and ``Q`` badly scaled. :func:`coordinates` gives each
augmented system well-conditioned state coordinates ``X = T Xs`` (diagonal balancing, then
input-normal: ``As As' + Bs Bs' = I`` on the reachable subspace, then the states divided by their
largest response to a unit input), built from ``(A, B)`` alone, so that they are the same whatever
the coordinates the plant came in (up to an orthogonal change, which changes no eigenvalue), and
an input scaling ``U = S Us``; the frequency route's whole-circle check runs in them
(:func:`pipeline.iqc.frequency.fdi_holds`).

The KYP route is coordinate-dependent, by choice: its margin ``eps I`` acts on ``[X; U]`` in the
plant's coordinates, which adds ``eps (1 + ||(zI - A)^{-1} B||^2)`` to the normalised
``gamma^2`` at worst (a pole at 0.999 with ``B = 1``: 1414 for a true 1000 at ``eps = 1e-6``;
with ``B = 1e-3`` and ``C = 1e3``, 1000.001). Its gamma is still an upper bound in any coordinates:
the certificate is checked by the eigenvalues of the assembled LMI at ``eps = 0``. The two
coordinate-free margins tried were worse on the benchmark cases: posing the SDP in the
coordinates of :func:`coordinates` made Clarabel 3 to 8 times slower and SCS unverified on the
"small" case (input-normal coordinates magnify the weakly reachable filter states), and a state
margin ``eps I / kappa`` (``kappa`` the peak of ``||(zI - A)^{-1} B||^2``) left SCS's first-order
accuracy uncovered (unverified on "small"). The frequency route, which the study uses, has its
margin on the free inputs only. ``tests/test_iqc_scaling.py`` shows what the KYP route does.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from lftgym.control.hinf import input_normal
from pipeline.iqc.multipliers import Filter


class PlantSignals:
    """The re-centred plant's signals as matrices over ``[x; U]`` (before any filter exists)."""

    def __init__(self, G: dict[str, np.ndarray], theta_keep: np.ndarray, n_q: int,
                 inputs: list[int], outputs: list[int]) -> None:
        nx = G["xx"].shape[0]
        self.nx, self.n_theta, self.n_q, self.n_d = nx, len(theta_keep), n_q, len(inputs)
        self.nU = self.n_theta + n_q + self.n_d
        self.theta_pos = -np.ones(G["xw"].shape[1], dtype=int)
        self.theta_pos[theta_keep] = np.arange(len(theta_keep))
        self.d_pos = -np.ones(G["xu"].shape[1], dtype=int)
        self.d_pos[inputs] = np.arange(len(inputs))

        def row(gx, gw, gu):
            return np.hstack([gx, gw[:, theta_keep], np.zeros((gx.shape[0], n_q)), gu[:, inputs]])

        self.A, xrow = G["xx"], row(G["xx"], G["xw"], G["xu"])
        self.B = xrow[:, nx:]
        self._phi = row(G["wx"], G["ww"], G["wu"])
        self.y = row(G["yx"], G["yw"], G["yu"])[outputs]

    def _select(self, offset: int, pos) -> np.ndarray:
        S = np.zeros((len(pos), self.nx + self.nU))
        S[np.arange(len(pos)), self.nx + offset + np.asarray(pos, dtype=int)] = 1.0
        return S

    def phi(self, rows) -> np.ndarray:
        """``varphi[rows]``, the inputs of Delta."""
        return self._phi[rows]

    def theta(self, cols) -> np.ndarray:
        """``vartheta[cols]`` (each must be a kept channel)."""
        return self._select(0, self.theta_pos[cols])

    def q(self, sl: slice) -> np.ndarray:
        """Increment channels ``q[sl]`` of the rate-bounded blocks."""
        return self._select(self.n_theta, np.arange(self.n_q)[sl])

    def d(self, cols) -> np.ndarray:
        """Performance inputs, by LFT input index."""
        return self._select(self.n_theta + self.n_q, self.d_pos[cols])


class Augmented:
    """Plant plus basis filters: ``X(k+1) = A X + B U``; filters are driven by plant signals."""

    def __init__(self, sig: PlantSignals) -> None:
        self.sig = sig
        self._filters: list[tuple[Filter, np.ndarray]] = []
        self._offsets: list[int] = []
        self.A = self.B = None

    def add_filter(self, filt: Filter, drive: np.ndarray) -> int:
        """Register a filter driven by the plant signal ``drive`` (over ``[x; U]``); returns a handle."""
        if self.A is not None:
            raise RuntimeError("add_filter after finalize")
        self._filters.append((filt, drive))
        return len(self._filters) - 1

    def finalize(self) -> None:
        """Build the augmented ``A``, ``B`` (block lower-triangular: plant, then the filters)."""
        sig, nx = self.sig, self.sig.nx
        n = nx
        for filt, _ in self._filters:
            self._offsets.append(n)
            n += filt.A.shape[0]
        self.nX = n
        A = np.zeros((n, n))
        B = np.zeros((n, sig.nU))
        A[:nx, :nx], B[:nx] = sig.A, sig.B
        for (filt, drive), off in zip(self._filters, self._offsets):
            k = filt.A.shape[0]
            A[off:off + k, off:off + k] = filt.A
            A[off:off + k, :nx] = filt.B @ drive[:, :nx]
            B[off:off + k] = filt.B @ drive[:, nx:]
        self.A, self.B = A, B

    @property
    def dim(self) -> int:
        """Size of the LMI: augmented states plus free inputs."""
        return self.nX + self.sig.nU

    def lift(self, S: np.ndarray) -> np.ndarray:
        """A plant signal over ``[x; U]`` as a matrix over ``[X; U]``."""
        nx = self.sig.nx
        return np.hstack([S[:, :nx], np.zeros((S.shape[0], self.nX - nx)), S[:, nx:]])

    def _state_part(self, h: int, C: np.ndarray) -> np.ndarray:
        filt, off = self._filters[h][0], self._offsets[h]
        out = np.zeros((C.shape[0], self.nX + self.sig.nU))
        out[:, off:off + filt.A.shape[0]] = C
        return out

    def output(self, h: int) -> np.ndarray:
        """The filter's output ``C f + D drive`` over ``[X; U]``."""
        filt, drive = self._filters[h]
        return self._state_part(h, filt.C) + self.lift(filt.D @ drive)

    def next_state(self, h: int) -> np.ndarray:
        """The filter's next state ``A f + B drive`` over ``[X; U]``."""
        filt, drive = self._filters[h]
        return self._state_part(h, filt.A) + self.lift(filt.B @ drive)

    def perf(self) -> tuple[np.ndarray, np.ndarray]:
        """``Fy`` (performance outputs) and ``Fd`` (performance inputs) over ``[X; U]``."""
        sig = self.sig
        return self.lift(sig.y), self.lift(sig.d(np.flatnonzero(sig.d_pos >= 0)))


@dataclass(frozen=True)
class Coordinates:
    """Well-conditioned coordinates ``X = T Xs``, ``U = S Us`` of an augmented system.

    Attributes
    ----------
    T, S : arrays
        The state transformation (invertible) and the input scaling (diagonal, positive).
    A, B : arrays
        ``T^{-1} A T`` and ``T^{-1} B S``.
    """

    T: np.ndarray
    S: np.ndarray
    A: np.ndarray
    B: np.ndarray

    def form(self, Q: np.ndarray) -> np.ndarray:
        """``W' Q W`` with ``W = diag(T, S)``: the quadratic form ``Q`` in these coordinates."""
        W = sla.block_diag(self.T, self.S)
        return W.T @ Q @ W


_coordinates_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def coordinates(aug: Augmented) -> Coordinates:
    """Input-normal coordinates of ``aug``, states divided by their peak gain, unit inputs (cached).

    ``T`` is :func:`lftgym.control.hinf.input_normal`'s (exact diagonal balancing, applied first,
    then the controllability Gramian made ``I``), times ``sqrt(kappa)``, ``kappa`` the largest
    ``||(zI - A)^{-1} B||_F^2`` on a grid of 128 frequencies and at the angles of the poles, so that
    a unit input drives no state above about 1 at any frequency. ``S`` then gives the columns of
    ``T^{-1} B S`` unit norm (1 for a column of zeros).
    """
    if aug not in _coordinates_cache:
        d, T = input_normal(aug.A, aug.B)
        A, B = aug.A * d[None, :] / d[:, None], aug.B / d[:, None]     # exact: powers of two
        A, B, T = np.linalg.solve(T, A @ T), np.linalg.solve(T, B), d[:, None] * T
        root = np.sqrt(_peak_gain2(A, B))
        norms = np.linalg.norm(B, axis=0) / root
        S = np.diag(1.0 / np.where(norms > 0, norms, 1.0))
        _coordinates_cache[aug] = Coordinates(T * root, S, A, B @ S / root)
    return _coordinates_cache[aug]


def _peak_gain2(A: np.ndarray, B: np.ndarray) -> float:
    """``max ||(e^{iw} I - A)^{-1} B||_F^2`` over a grid and the pole angles (1 when it is 0)."""
    poles = np.linalg.eigvals(A)
    w = np.unique(np.concatenate([np.linspace(0.0, np.pi, 128), np.abs(np.angle(poles))]))
    lhs = np.exp(1j * w)[:, None, None] * np.eye(A.shape[0]) - A
    resp = np.linalg.solve(lhs, np.broadcast_to(B.astype(complex), (len(w), *B.shape)))
    peak = float(np.max(np.sum(np.abs(resp) ** 2, axis=(1, 2))))
    return peak if np.isfinite(peak) and peak > 0 else 1.0


def quadratic_form(terms, Fy: np.ndarray, Fd: np.ndarray, gamma2, eps: float):
    """``Q = sum F' M F + Fy' Fy - gamma2 Fd' Fd + eps I`` (cvxpy expression or array)."""
    n = Fy.shape[1]
    const = Fy.T @ Fy + eps * np.eye(n)
    parts = [F.T @ M @ F for F, M in terms]
    return sum(parts, const) - gamma2 * (Fd.T @ Fd)


def lmi(aug: Augmented, P, Q):
    """``[A B]' P [A B] - [I 0]' P [I 0] + Q`` for a cvxpy or numeric P (P may be 0 x 0)."""
    if aug.nX == 0:
        return Q
    W = np.hstack([aug.A, aug.B])
    E = np.eye(aug.nX, aug.dim)
    return W.T @ P @ W - E.T @ P @ E + Q


def symmetric(M):
    """``(M + M') / 2``, for cvxpy expressions or arrays."""
    return 0.5 * (M + M.T)


def max_eig(M: np.ndarray) -> float:
    """Largest eigenvalue of the symmetric part of M."""
    return float(sla.eigvalsh(symmetric(M)).max())


def kyp_problem(aug: Augmented, terms, eps):
    """The cvxpy KYP SDP (``eps`` a float or a cvxpy Parameter); returns (P, gamma2, constraint).

    The margin ``eps I`` acts on the plant's own states too, so the gamma it gives depends on their
    coordinates (see the module docstring); the certificate check does not.
    """
    P = cp.Variable((aug.nX, aug.nX), symmetric=True, name="P") if aug.nX else np.zeros((0, 0))
    g = cp.Variable(nonneg=True, name="gamma2")
    Fy, Fd = aug.perf()
    L = lmi(aug, P, quadratic_form(terms, Fy, Fd, g, eps))
    return P, g, symmetric(L) << 0
