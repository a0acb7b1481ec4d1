"""A batched fixed-step RK4 integrator with inputs held over each step (zero-order hold)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lftgym.backend import array_namespace, jax_module
from lftgym.errors import ShapeError

Derivative = Callable[[np.ndarray, np.ndarray], np.ndarray]


#: the classic RK4 tableau as stages ``k_i = f(x + c_i h k_{i-1})``, ``x + h sum_i b_i k_i``
_RK4_C = (0.0, 0.5, 0.5, 1.0)
_RK4_B = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


def rk4_step(f: Derivative, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
    """Advance ``x' = f(x, u)`` by ``dt`` with ``u`` held, in ``substeps`` classic RK4 steps.

    ``x`` and ``u`` may carry any leading batch shape; the whole batch advances at once. On JAX
    arrays the four stages are one ``lax.scan`` over the tableau, so that ``f`` is traced (and
    compiled, and differentiated) once rather than four times; on numpy the classic formula.
    """
    h = dt / substeps
    if array_namespace(x, u) is not np:
        return _rk4_scan(f, x, u, h, substeps)
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _rk4_scan(f: Derivative, x, u, h: float, substeps: int):
    """:func:`rk4_step` on JAX arrays: the stages as a ``lax.scan`` over the tableau."""
    jax = jax_module()
    jnp = jax.numpy
    tableau = jnp.array([_RK4_C, _RK4_B]).T

    for _ in range(substeps):
        def stage(carry, cb, x0=x):
            k, total = carry
            k = f(x0 + (cb[0] * h) * k, u)
            return (k, total + cb[1] * k), None

        zero = jnp.zeros_like(x)
        (_, total), _ = jax.lax.scan(stage, (zero, zero), tableau)
        x = x + h * total
    return x


def simulate(f: Derivative, x0, u, dt: float, *, substeps: int = 1) -> np.ndarray:
    """Integrate a batch of trajectories under piecewise-constant inputs.

    Parameters
    ----------
    f : callable
        Vectorised derivative ``f(x, u)``.
    x0 : array, shape (..., n)
    u : array, shape (..., N, nu)
        Input held constant over each of the N steps.
    dt : float
        Step length.
    substeps : int
        RK4 steps per input sample.

    Returns
    -------
    array, shape (..., N + 1, n)
        The state at the sample instants, starting with ``x0``.
    """
    x0 = np.asarray(x0)
    u = np.asarray(u)
    if u.ndim < 2 or u.shape[:-2] != x0.shape[:-1]:
        raise ShapeError(f"u must have shape batch + (N, nu) with batch {x0.shape[:-1]}, got {u.shape}")
    if not dt > 0 or substeps < 1:
        raise ShapeError(f"need dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
    steps = u.shape[-2]
    out = np.empty(x0.shape[:-1] + (steps + 1, x0.shape[-1]), dtype=np.result_type(x0, u, float))
    out[..., 0, :] = x0
    x = out[..., 0, :]
    for k in range(steps):
        x = rk4_step(f, x, u[..., k, :], dt, substeps)
        out[..., k + 1, :] = x
    return out
