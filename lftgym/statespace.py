"""LTI state-space models, exact ZOH discretisation and the Van Loan noise covariance."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from lftgym._checks import as_finite_array, check_number
from lftgym.errors import ShapeError


def zoh(A, B, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation, the paper's eq. (4).

    Returns ``(A_d, B_d)`` with ``A_d = e^{A dt}`` and ``B_d = int_0^dt e^{A s} ds B``, both from
    one matrix exponential of the augmented matrix ``[[A, B], [0, 0]] dt``.
    """
    A = as_finite_array(A, "A", ndim=2)
    B = as_finite_array(B, "B", ndim=2)
    n, nu = A.shape[0], B.shape[1]
    if A.shape != (n, n) or B.shape[0] != n:
        raise ShapeError(f"A must be square and B must have as many rows: got A {A.shape}, B {B.shape}")
    if not dt > 0:
        raise ShapeError(f"the sample time must be positive, got {dt}")
    aug = np.zeros((n + nu, n + nu))
    aug[:n, :n] = A
    aug[:n, n:] = B
    e = expm(aug * dt)
    return e[:n, :n], e[:n, n:]


def van_loan(A, Q, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``x' = A x + w`` with white ``w`` of intensity ``Q`` (Van Loan 1978).

    Returns ``(A_d, Q_d)`` where ``Q_d = int_0^dt e^{A s} Q e^{A^T s} ds`` is the covariance of the
    discrete process noise.
    """
    A = as_finite_array(A, "A", ndim=2)
    Q = as_finite_array(Q, "Q", ndim=2)
    n = A.shape[0]
    if A.shape != (n, n) or Q.shape != (n, n):
        raise ShapeError(f"A and Q must be square of one size, got {A.shape} and {Q.shape}")
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -A
    m[:n, n:] = Q
    m[n:, n:] = A.T
    e = expm(m * dt)
    Ad = e[n:, n:].T
    Qd = Ad @ e[:n, n:]
    return Ad, 0.5 * (Qd + Qd.T)


@dataclass(frozen=True)
class StateSpace:
    """An LTI system ``(A, B, C, D)``; continuous when ``dt`` is None, discrete otherwise."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float | None = None

    def __post_init__(self) -> None:
        A, B, C, D = (as_finite_array(m, name, ndim=2) for m, name in
                      ((self.A, "A"), (self.B, "B"), (self.C, "C"), (self.D, "D")))
        n = A.shape[0]
        if A.shape != (n, n) or B.shape[0] != n or C.shape[1] != n or D.shape != (C.shape[0], B.shape[1]):
            raise ShapeError(f"inconsistent state-space shapes: A {A.shape}, B {B.shape}, "
                             f"C {C.shape}, D {D.shape}")
        for name, m in (("A", A), ("B", B), ("C", C), ("D", D)):
            object.__setattr__(self, name, m)
        if self.dt is not None:
            object.__setattr__(self, "dt", check_number(self.dt, "dt (the sample time; None: continuous)",
                                                        low=0.0, open_low=True))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    @property
    def poles(self) -> np.ndarray:
        """Eigenvalues of A."""
        return np.linalg.eigvals(self.A)

    def is_stable(self, margin: float = 0.0) -> bool:
        """Hurwitz (continuous) or Schur (discrete) stability, with a margin."""
        poles = self.poles
        if self.dt is None:
            return bool(np.all(poles.real < -margin))
        return bool(np.all(np.abs(poles) < 1.0 - margin))

    def discretize(self, dt: float) -> StateSpace:
        """Exact ZOH discretisation (eq. (4)); C and D are unchanged."""
        if self.dt is not None:
            raise ShapeError("the system is already discrete")
        Ad, Bd = zoh(self.A, self.B, dt)
        return StateSpace(Ad, Bd, self.C, self.D, dt)

    def simulate(self, u, x0=None) -> tuple[np.ndarray, np.ndarray]:
        """Simulate a discrete system over a batch of input sequences.

        Parameters
        ----------
        u : array, shape (..., N, nu)
        x0 : array, shape (..., n), optional (zero by default)

        Returns
        -------
        x : array, shape (..., N + 1, n)
        y : array, shape (..., N, ny)
        """
        if self.dt is None:
            raise ShapeError("simulate needs a discrete system; call discretize(dt) first")
        u = np.asarray(u, dtype=float)
        if u.ndim < 2 or u.shape[-1] != self.nu:
            raise ShapeError(f"u must have shape (..., N, {self.nu}), got {u.shape}")
        batch, steps = u.shape[:-2], u.shape[-2]
        x = np.zeros(batch + (steps + 1, self.n))
        if x0 is not None:
            x[..., 0, :] = x0
        # x(k+1) = A x(k) + B u(k): the input term for all k at once, the recursion in time.
        bu = u @ self.B.T
        for k in range(steps):
            x[..., k + 1, :] = x[..., k, :] @ self.A.T + bu[..., k, :]
        y = x[..., :-1, :] @ self.C.T + u @ self.D.T
        return x, y
