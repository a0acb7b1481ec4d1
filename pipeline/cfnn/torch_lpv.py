"""A polynomial LPV matrix ``M(rho)`` evaluated in torch: batched and differentiable in rho."""

from __future__ import annotations

import numpy as np
import torch

from lftgym.errors import ShapeError
from lftgym.polylpv import PolyLPV


class TorchPolyLPV:
    """``M(rho) = sum_alpha rho^alpha M_alpha`` of a :class:`~lftgym.PolyLPV`, in torch.

    The monomials are built from a table of powers ``rho_j^k`` (cumulative products), from which
    a one-hot matrix product picks each term's factors (exactly: ``x * 1 + 0 * y = x``), so the
    gradient is exact everywhere, ``rho = 0`` included (``torch.pow`` with a zero exponent would
    give ``0 * inf`` there).

    Parameters
    ----------
    lpv : PolyLPV
        The polynomial LPV system (eq. (1), (7)); its ``exponents`` (T, l) and ``coefficients``
        (T, r, c) are copied into torch.
    dtype : torch.dtype
        Floating type; float64 (the default) is needed to resolve losses of order 1e-8 and below.

    Attributes
    ----------
    n_loss_terms : int
        Number of terms that vary with rho (all but the constant one): the width of
        :meth:`loss_monomials`.
    """

    def __init__(self, lpv: PolyLPV, *, dtype: torch.dtype = torch.float64) -> None:
        if not isinstance(lpv, PolyLPV):
            raise ShapeError(f"lpv must be a lftgym.PolyLPV, got {type(lpv).__name__}")
        self.n_params = lpv.n_params
        self.n_terms, self.n_rows, self.n_cols = lpv.coefficients.shape
        self.dtype = dtype
        self.exponents = torch.as_tensor(lpv.exponents, dtype=torch.long)
        self.coefficients = torch.as_tensor(lpv.coefficients, dtype=dtype)
        self._max_power = int(lpv.exponents.max(initial=0))
        self._select = self._selector(self.exponents)
        # (T, r * c): the matrix of all terms flattened, so that M(rho) is one matrix product.
        self._flat = self.coefficients.reshape(self.n_terms, -1)
        # The loss of eq. (13) only sees the terms that vary with rho and the rows they touch.
        varying = lpv.exponents.sum(axis=1) > 0
        rows = np.flatnonzero(np.any(lpv.coefficients[varying] != 0, axis=(0, 2)))
        self.n_loss_terms = int(varying.sum())
        self._loss_select = self._selector(self.exponents[torch.as_tensor(varying)])
        self._n_loss_rows = max(len(rows), 1)
        kept = lpv.coefficients[varying][:, rows if len(rows) else [0], :]     # (T', r', c)
        self._loss_coef = torch.as_tensor(kept.transpose(2, 0, 1).reshape(self.n_cols, -1), dtype=dtype)

    def _as_rho(self, rho) -> torch.Tensor:
        rho = torch.as_tensor(rho, dtype=self.dtype)
        if rho.shape[-1:] != (self.n_params,):
            raise ShapeError(f"rho must have last dimension {self.n_params}, got {tuple(rho.shape)}")
        return rho

    def _selector(self, exponents: torch.Tensor) -> torch.Tensor:
        """One-hot (l * (P + 1), l * T) matrix picking ``rho_j^{alpha_tj}`` from the power table."""
        n_terms, width = exponents.shape[0], self._max_power + 1
        sel = torch.zeros(self.n_params * width, self.n_params * n_terms, dtype=self.dtype)
        j = torch.arange(self.n_params)[:, None]
        sel[j * width + exponents.T, j * n_terms + torch.arange(n_terms)[None, :]] = 1.0
        return sel

    def _monomials(self, rho, sel: torch.Tensor, n_terms: int) -> torch.Tensor:
        rho = self._as_rho(rho)
        powers = [torch.ones_like(rho), rho][:self._max_power + 1]
        for _ in range(self._max_power - 1):
            powers.append(powers[-1] * rho)
        table = torch.stack(powers, dim=-1).flatten(-2)              # (..., l * (P + 1))
        return (table @ sel).unflatten(-1, (self.n_params, n_terms)).prod(dim=-2)

    def monomials(self, rho) -> torch.Tensor:
        """Values ``rho^alpha`` of every term, shape ``(..., T)``.

        The powers ``rho_j^k`` are cumulative products; a one-hot matrix product picks
        ``rho_j^{alpha_j}`` for each term and parameter, and a product over the parameters
        gives the monomial: a few dense operations whose gradient is exact everywhere.
        """
        return self._monomials(rho, self._select, self.n_terms)

    def loss_monomials(self, rho) -> torch.Tensor:
        """Monomials of the terms that vary with rho, shape ``(..., T')`` (input of :meth:`data_loss`)."""
        return self._monomials(rho, self._loss_select, self.n_loss_terms)

    def matrices(self, rho) -> torch.Tensor:
        """``M(rho)`` of shape ``(..., r, c)`` for ``rho`` of shape ``(..., l)``."""
        mono = self.monomials(rho)
        return (mono @ self._flat).reshape(*mono.shape[:-1], self.n_rows, self.n_cols)

    def data_loss(self, rho_hat, w, mono_rho) -> torch.Tensor:
        """Mean over samples of ``||(M(rho) - M(rho_hat)) w||_2^2``, the data term of eq. (13).

        ``mono_rho`` holds :meth:`loss_monomials` of the true rho (fixed during training, so
        computed once). ``M`` is linear in its coefficients, so the difference is
        ``sum_alpha (rho^alpha - rho_hat^alpha) M_alpha w``: the constant term cancels and rows
        that no varying term touches are zero; both are left out, exactly.
        """
        diff = mono_rho - self.loss_monomials(rho_hat)                              # (N, T')
        coef_w = (w @ self._loss_coef).reshape(w.shape[0], diff.shape[-1], self._n_loss_rows)
        resid = (diff[..., None] * coef_w).sum(dim=1)                               # (N, r')
        return (resid * resid).sum(dim=-1).mean()

    def mean_data_loss(self, rho, rho_hat, w, *, chunk: int = 8192) -> float:
        """The data term of eq. (13) over a whole data set (numpy or torch in), without gradients."""
        rho, rho_hat = self._as_rho(rho), self._as_rho(rho_hat)
        w = torch.as_tensor(w, dtype=self.dtype)
        total = 0.0
        with torch.no_grad():
            for start in range(0, rho.shape[0], chunk):
                sl = slice(start, start + chunk)
                n = rho[sl].shape[0]
                total += float(self.data_loss(rho_hat[sl], w[sl], self.loss_monomials(rho[sl]))) * n
        return total / rho.shape[0]
