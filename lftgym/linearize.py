"""Jacobians of a nonlinear system at a point: complex step (default) or central differences."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lftgym.errors import ShapeError
from lftgym.statespace import StateSpace
from lftgym.system import NonlinearSystem


def jacobian(fun: Callable[[np.ndarray], np.ndarray], z0, *, method: str = "complex-step",
             step: float | None = None) -> np.ndarray:
    """Jacobian of ``fun`` at ``z0``; all directions are evaluated in one batched call.

    ``method="complex-step"`` uses ``Im f(z + i h e_j) / h`` with ``h = 1e-30`` (exact to
    rounding; ``fun`` must accept complex input), ``"central"`` uses central differences.
    """
    z0 = np.asarray(z0, dtype=float)
    n = z0.size
    if method == "complex-step":
        h = 1e-30 if step is None else step
        probes = z0[None, :] + 1j * h * np.eye(n)
        try:
            values = np.asarray(fun(probes))
        except (TypeError, ValueError) as exc:
            raise ShapeError(f"the function does not accept complex input ({exc}); "
                             "use method='central'") from exc
        return (values.imag / h).T
    if method == "central":
        h = 1e-6 * np.maximum(1.0, np.abs(z0)) if step is None else np.full(n, step)
        probes = np.concatenate([z0 + np.diag(h), z0 - np.diag(h)])
        values = np.asarray(fun(probes), dtype=float)
        return ((values[:n] - values[n:]) / (2.0 * h[:, None])).T
    raise ShapeError(f"unknown differentiation method {method!r}; use 'complex-step' or 'central'")


def linearize(system: NonlinearSystem, x0, u0, *, method: str = "complex-step") -> StateSpace:
    """Continuous-time linearisation ``(A, B, C, D)`` of ``system`` at ``(x0, u0)``."""
    x0, u0 = system.check_point(x0, u0)
    if x0.ndim != 1 or u0.ndim != 1:
        raise ShapeError("linearize takes one operating point: x0 of shape (n,) and u0 of shape (nu,)")
    n = system.n
    z0 = np.concatenate([x0, u0])
    jf = jacobian(lambda z: system.f(z[..., :n], z[..., n:]), z0, method=method)
    jh = jacobian(lambda z: system.h(z[..., :n], z[..., n:]), z0, method=method)
    return StateSpace(jf[:, :n], jf[:, n:], jh[:, :n], jh[:, n:])
