"""The IPM's decision vector: reduced coordinates of cvxpy variables (a symmetric variable by its
upper triangle) and the affine maps ``vec(expr(x)) = J x + offset`` of the multiplier expressions
over them (:mod:`pipeline.iqc.ipm` assembles its Schur complement through these ``J``).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.sparse as sp


class Parametrisation:
    """Reduced coordinates of cvxpy variables and the affine maps of expressions over them.

    A symmetric ``n x n`` variable counts ``n (n + 1) / 2`` coordinates (its upper triangle).
    """

    def __init__(self, variables: list[cp.Variable]) -> None:
        for v in variables:
            extra = sorted(k for k, on in v.attributes.items() if on and k != "symmetric")
            if extra:
                raise TypeError(f"variable {v.name()} has attributes {extra}; the IPM solver takes plain "
                                f"or symmetric variables (state constraints explicitly)")
        self.variables = variables
        maps, start, self._slices = [], 0, []
        for v in variables:
            P = _reduction(v)
            maps.append(P)
            self._slices.append(slice(start, start + P.shape[1]))
            start += P.shape[1]
        self.size = start
        self._P = {id(v): (P, sl) for v, P, sl in zip(variables, maps, self._slices)}

    def affine(self, expr, n_columns: int) -> tuple[sp.csr_matrix, np.ndarray]:
        """``vec(expr(x)) = J x + offset`` (row-major entries; exact for affine expressions).

        ``J`` has ``n_columns >= size`` columns (the trailing ones zero).
        """
        self.assign(np.zeros(self.size))
        shape = expr.shape if expr.shape else (1,)
        n_entries = int(np.prod(shape))
        offset = np.asarray(expr.value, dtype=float).reshape(shape, order="F")
        grads = expr.grad
        J = sp.csr_matrix((n_entries, n_columns))
        for v in expr.variables():
            P, sl = self._P[id(v)]
            # cvxpy: grad[v] is (v.size, expr.size) over column-major entries
            Jv = sp.csr_matrix(grads[v]).T @ P
            Jv = _to_row_major(sp.csr_matrix(Jv), shape)
            J = J + sp.hstack([sp.csr_matrix((n_entries, sl.start)), Jv,
                               sp.csr_matrix((n_entries, n_columns - sl.stop))], format="csr")
        return J.tocsr(), offset.reshape(-1)

    def assign(self, x: np.ndarray) -> None:
        """Set every cvxpy variable's value from the reduced coordinates ``x``."""
        for v, sl in zip(self.variables, self._slices):
            P, _ = self._P[id(v)]
            v.value = (P @ x[sl]).reshape(v.shape if v.shape else (), order="F")


def _reduction(v: cp.Variable) -> sp.csr_matrix:
    """Column-major entries of ``v`` from its reduced coordinates (upper triangle if symmetric)."""
    if v.attributes.get("symmetric"):
        n = v.shape[0]
        iu, ju = np.triu_indices(n)
        rows = np.concatenate([iu + n * ju, ju + n * iu])
        cols = np.concatenate([np.arange(len(iu))] * 2)
        P = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n * n, len(iu)))
        P.data[:] = 1.0        # diagonal entries were summed twice
        return P
    return sp.identity(max(v.size, 1), format="csr")


def _to_row_major(J: sp.csr_matrix, shape) -> sp.csr_matrix:
    """The rows of ``J`` (column-major entries of a matrix of ``shape``) in row-major order."""
    if len(shape) < 2:
        return J
    r, c = shape
    perm = np.arange(r * c).reshape((r, c), order="F").reshape(-1)   # row-major position -> F index
    return J[perm]


def symmetrised(J: sp.csr_matrix, offset: np.ndarray, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """The affine map ``J x + offset`` of an ``n x n`` matrix's row-major entries made symmetric,
    ``(M + M') / 2``."""
    perm = np.arange(n * n).reshape(n, n).T.reshape(-1)
    return ((J + J[perm]) * 0.5).tocsr(), 0.5 * (offset + offset[perm])
