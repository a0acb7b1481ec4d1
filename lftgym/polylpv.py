"""Polynomial LPV systems, the paper's eq. (1) with matrices polynomial in rho (eq. (7))."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.backend import array_namespace
from lftgym.errors import ShapeError


class PolyLPV:
    """A discrete-time LPV system whose matrix is a polynomial in the scheduling parameters.

    ``[x(k+1); y(k)] = M(rho(k)) [x(k); u(k)]`` with
    ``M(rho) = sum_alpha rho^alpha M_alpha`` (eq. (1), (7)). :meth:`monomials`, :meth:`matrices`
    and :meth:`step` are backend-generic (numpy, complex included, or JAX arrays:
    :func:`~lftgym.backend.array_namespace`), so the compiled simulators step the same model.

    Parameters
    ----------
    param_names : sequence of str
        Names of the scheduling parameters rho, in order.
    terms : mapping of exponent tuple to array
        Each key has one non-negative integer per parameter; each value is a coefficient matrix
        of shape ``(nx + ny, nx + nu)``. The key ``(0, ..., 0)`` holds the nominal matrices.
    nx, nu : int
        Numbers of states and inputs; ``ny`` follows from the coefficient shape.
    """

    def __init__(self, param_names: Sequence[str], terms: Mapping[tuple[int, ...], np.ndarray],
                 nx: int, nu: int) -> None:
        self.param_names = tuple(param_names)
        l = len(self.param_names)
        if not terms:
            raise ShapeError("a PolyLPV needs at least one term")
        exps, coefs = [], []
        shape = None
        for key, value in terms.items():
            key = tuple(int(e) for e in key)
            if len(key) != l or any(e < 0 for e in key):
                raise ShapeError(f"exponent {key} must have {l} non-negative integers")
            value = as_finite_array(value, f"coefficient of {key}", ndim=2)
            shape = value.shape if shape is None else shape
            if value.shape != shape:
                raise ShapeError(f"coefficient of {key} has shape {value.shape}, others {shape}")
            exps.append(key)
            coefs.append(value)
        if shape[1] != nx + nu or shape[0] < nx:
            raise ShapeError(f"coefficients must have shape (nx + ny, nx + nu) = (>= {nx}, {nx + nu}), "
                             f"got {shape}")
        self.nx, self.nu, self.ny = int(nx), int(nu), shape[0] - int(nx)
        self.exponents = np.array(exps, dtype=int).reshape(len(exps), l)
        self.coefficients = np.stack(coefs)

    @property
    def terms(self) -> dict[tuple[int, ...], np.ndarray]:
        """The terms as a mapping exponent tuple -> coefficient matrix."""
        return {tuple(int(e) for e in exp): c for exp, c in zip(self.exponents, self.coefficients)}

    @property
    def n_params(self) -> int:
        """Number of scheduling parameters l."""
        return len(self.param_names)

    @property
    def degree(self) -> int:
        """Total degree of the polynomial."""
        return int(self.exponents.sum(axis=1).max())

    def monomials(self, rho) -> np.ndarray:
        """Values ``rho^alpha`` of every term, shape ``(..., n_terms)``."""
        xp = array_namespace(rho)
        rho = xp.asarray(rho)
        if rho.shape[-1:] != (self.n_params,):
            raise ShapeError(f"rho must have last dimension {self.n_params}, got {rho.shape}")
        return xp.prod(rho[..., None, :] ** self.exponents, axis=-1)

    def matrices(self, rho) -> np.ndarray:
        """``M(rho)`` of shape ``(..., nx + ny, nx + nu)`` for ``rho`` of shape ``(..., l)``."""
        return array_namespace(rho).einsum("...t,trc->...rc", self.monomials(rho), self.coefficients)

    def step(self, x, u, rho) -> tuple[np.ndarray, np.ndarray]:
        """One step: returns ``(x(k+1), y(k))`` over any leading batch shape."""
        xp = array_namespace(x, u, rho)
        z = xp.concatenate([xp.asarray(x), xp.asarray(u)], axis=-1)
        out = xp.einsum("...rc,...c->...r", self.matrices(rho), z)
        return out[..., :self.nx], out[..., self.nx:]

    def __repr__(self) -> str:
        return (f"PolyLPV(params={list(self.param_names)}, nx={self.nx}, nu={self.nu}, ny={self.ny}, "
                f"terms={len(self.exponents)}, degree={self.degree})")
