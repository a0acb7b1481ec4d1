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
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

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
    """The cvxpy KYP SDP (``eps`` a float or a cvxpy Parameter); returns (P, gamma2, constraint)."""
    P = cp.Variable((aug.nX, aug.nX), symmetric=True, name="P") if aug.nX else np.zeros((0, 0))
    g = cp.Variable(nonneg=True, name="gamma2")
    Fy, Fd = aug.perf()
    L = lmi(aug, P, quadratic_form(terms, Fy, Fd, g, eps))
    return P, g, symmetric(L) << 0
