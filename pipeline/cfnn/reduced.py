"""The reduced-parameter system: ``M_hat(mu) = M(W mu + b)`` as a PolyLPV, its LFT, bounds and encoder."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.backend import array_namespace
from lftgym.errors import ConfigError, ShapeError
from lftgym.lft import LFT
from lftgym.polylpv import PolyLPV
from pipeline.coverage_data import ranges_and_increments
from pipeline.lft import realize as realize_lft

Poly = dict[tuple[int, ...], float]


class Encoder:
    """``mu = eta(W1 z_bar)`` over any leading batch shape (for quasi-LPV simulation), on numpy or
    JAX arrays (:func:`~lftgym.backend.array_namespace`: the compiled loops trace it).

    ``c = (W1 z - shift) / scale``, then ``c = g(W_k c + b_k)`` for each layer, with ``g`` tanh
    (the CFNN, eq. (11)) or the identity (the linear PCA encoder), plus ``linear @ c1`` (the
    CFNN's linear path, :class:`~pipeline.cfnn.network.CascadeNet`). With ``trim_exact`` the
    value at the operating point (``rho = 0``) is subtracted, ``mu = eta(rho) - eta(0)`` (the
    CFNN's trim-exact encoder), so ``mu = 0`` exactly at trim.

    Parameters
    ----------
    W1 : array, shape (l, n + nu)
        The fixed first layer, eq. (10).
    layers : sequence of (weight, bias)
        Encoder layers after the first; the last has ``m`` outputs.
    shift, scale : array, shape (l,)
        Fixed standardisation of rho.
    activation : {'tanh', 'linear'}
    nx : int, optional
        Number of states (the first ``nx`` entries of z_bar); needed by :meth:`from_state`.
    trim_exact : bool
        Subtract the layers' value at ``rho = 0``.
    linear : array, shape (m, l), optional
        The linear path from the standardised rho to mu.
    """

    def __init__(self, W1, layers: Sequence[tuple[np.ndarray, np.ndarray]], *, shift, scale,
                 activation: str = "tanh", nx: int | None = None, trim_exact: bool = False,
                 linear: np.ndarray | None = None) -> None:
        if activation not in ("tanh", "linear"):
            raise ConfigError(f"activation must be 'tanh' or 'linear', got {activation!r}")
        self.W1 = as_finite_array(W1, "W1", ndim=2)
        self.layers = [(as_finite_array(w, "encoder weight", ndim=2),
                        as_finite_array(b, "encoder bias", ndim=1)) for w, b in layers]
        self.shift = as_finite_array(shift, "shift", ndim=1)
        self.scale = as_finite_array(scale, "scale", ndim=1)
        self.activation = activation
        self.nx = None if nx is None else int(nx)
        self.trim_exact = bool(trim_exact)
        self.m = self.layers[-1][0].shape[0]
        self.linear = None if linear is None else as_finite_array(linear, "linear path", ndim=2)
        if self.linear is not None and self.linear.shape != (self.m, self.W1.shape[0]):
            raise ShapeError(f"the linear path must have shape (m, l) = ({self.m}, {self.W1.shape[0]}), "
                             f"got {self.linear.shape}")

    @property
    def n_inputs(self) -> int:
        """Length of z_bar = [x_bar; u_bar]."""
        return self.W1.shape[1]

    def rho(self, z_bar) -> np.ndarray:
        """Scheduling parameters ``rho = W1 z_bar``, eq. (10)."""
        z_bar = _numeric(z_bar)
        if z_bar.shape[-1:] != (self.n_inputs,):
            raise ShapeError(f"z_bar must have last dimension {self.n_inputs} (states then inputs), "
                             f"got shape {z_bar.shape}")
        return z_bar @ self.W1.T

    def from_rho(self, rho) -> np.ndarray:
        """``mu = eta(rho)``, eq. (11) (``eta(rho) - eta(0)`` with ``trim_exact``)."""
        rho = _numeric(rho)
        xp = array_namespace(rho)
        c = (rho.reshape(-1, rho.shape[-1]) - self.shift) / self.scale
        if self.trim_exact:                  # the value at trim, in the same products as the samples
            c = xp.concatenate([c, (np.zeros((1, rho.shape[-1])) - self.shift) / self.scale])
        h = c
        for weight, bias in self.layers:
            h = h @ weight.T + bias
            if self.activation == "tanh":
                h = xp.tanh(h)
        if self.linear is not None:
            h = h + c @ self.linear.T
        if self.trim_exact:
            h = h[:-1] - h[-1:]
        return h.reshape(*rho.shape[:-1], self.m)

    def __call__(self, z_bar) -> np.ndarray:
        """``mu`` of shape ``(..., m)`` from ``z_bar`` of shape ``(..., n + nu)``."""
        return self.from_rho(self.rho(z_bar))

    def from_state(self, x_bar) -> np.ndarray:
        """``mu`` from the state alone, when rho depends on no input (the UAS: rho = [omega, lambda])."""
        if self.nx is None or np.any(self.W1[:, self.nx:] != 0):
            raise ConfigError("mu depends on the inputs (W1 has non-zero input columns) or nx is "
                              "unknown; call the encoder on z_bar = [x_bar; u_bar] instead")
        x_bar = _numeric(x_bar)
        if x_bar.shape[-1:] != (self.nx,):
            raise ShapeError(f"x_bar must have last dimension {self.nx}, got shape {x_bar.shape}")
        return self.from_rho(x_bar @ self.W1[:, :self.nx].T)


def _numeric(values):
    """``values`` as a float array of its own namespace (numpy or JAX), or complex where it is
    complex (the encoder is complex-step safe: the numpy adjoints of the falsification envs
    differentiate through it, :mod:`lftgym.envs.uas_gradients`)."""
    xp = array_namespace(values)
    values = xp.asarray(values)
    return xp.asarray(values, dtype=xp.result_type(values.dtype, float))


def _poly_mul(a: Poly, b: Poly) -> Poly:
    out: Poly = {}
    for ea, ca in a.items():
        for eb, cb in b.items():
            key = tuple(i + j for i, j in zip(ea, eb))
            out[key] = out.get(key, 0.0) + ca * cb
    return out


def _affine_powers(row: np.ndarray, offset: float, max_power: int) -> list[Poly]:
    """``(row . mu + offset)^k`` for k = 0..max_power as polynomials in mu (multinomial expansion)."""
    m = row.size
    unit = [tuple(int(i == j) for i in range(m)) for j in range(m)]
    base: Poly = {(0,) * m: float(offset)}
    for j in range(m):
        if row[j] != 0.0:
            base[unit[j]] = float(row[j])
    powers = [{(0,) * m: 1.0}]
    for _ in range(max_power):
        powers.append(_poly_mul(powers[-1], base))
    return powers


def expand_lpv(lpv: PolyLPV, W, b, *, names: Sequence[str] | None = None) -> PolyLPV:
    """The reduced LPV system ``M_hat(mu) = M(W mu + b)`` as an exact PolyLPV in mu, eq. (9).

    Each monomial ``rho^alpha = prod_j (W_j mu + b_j)^{alpha_j}`` is expanded by the multinomial
    theorem and its coefficient matrix distributed over the monomials of mu; terms whose matrix
    is exactly zero are dropped (the nominal term is always kept).

    Parameters
    ----------
    lpv : PolyLPV
        The l-parameter system.
    W : array, shape (l, m)
    b : array, shape (l,)
        The linear decoder ``rho_hat = W mu + b``, eq. (12).
    names : sequence of str, optional
        Names of the reduced parameters (default ``mu1 .. mum``).

    References
    ----------
    Eqs. (8a)-(9) and (12) of the paper.
    """
    W = as_finite_array(W, "decoder weight W", ndim=2)
    b = as_finite_array(b, "decoder bias b", ndim=1)
    l, m = W.shape
    if l != lpv.n_params or b.shape != (l,):
        raise ShapeError(f"decoder must have W of shape ({lpv.n_params}, m) and b of shape "
                         f"({lpv.n_params},), got {W.shape} and {b.shape}")
    names = tuple(names) if names is not None else tuple(f"mu{i + 1}" for i in range(m))
    if len(names) != m:
        raise ShapeError(f"{len(names)} names given for {m} reduced parameters")
    max_power = int(lpv.exponents.max(initial=0))
    powers = [_affine_powers(W[j], b[j], max_power) for j in range(l)]
    coef = np.zeros((comb(lpv.degree + m, m), *lpv.coefficients.shape[1:]))
    index: dict[tuple[int, ...], int] = {}
    for exp, mat in zip(lpv.exponents, lpv.coefficients):
        poly: Poly = {(0,) * m: 1.0}
        for j, e in enumerate(exp):
            if e:
                poly = _poly_mul(poly, powers[j][e])
        for key, c in poly.items():
            k = index.setdefault(key, len(index))
            coef[k] += c * mat
    zero = (0,) * m
    terms = {key: coef[k] for key, k in index.items() if key == zero or np.any(coef[k] != 0.0)}
    terms.setdefault(zero, np.zeros(lpv.coefficients.shape[1:]))
    return PolyLPV(names, terms, lpv.nx, lpv.nu)


def trajectory_bounds(mu) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of mu and of its increments from trajectories, for the IQC analysis.

    The trajectories are runs without gaps (:func:`pipeline.coverage_data.ranges_and_increments`).

    Parameters
    ----------
    mu : array, shape (batch, N, m) or (N, m)
        Reduced-parameter trajectories, time along the second-to-last axis.

    Returns
    -------
    bounds : array, shape (m, 2)
        ``(lower, upper)`` of each mu_i over all samples.
    rate : array, shape (m,)
        ``max |mu_i(k+1) - mu_i(k)|`` over all trajectories.
    """
    mu = as_finite_array(mu, "mu trajectories")
    if mu.ndim == 2:
        mu = mu[None]
    if mu.ndim != 3 or mu.shape[0] < 1 or mu.shape[1] < 2:
        raise ShapeError(f"mu trajectories must have shape (batch >= 1, N >= 2, m), got {mu.shape}")
    lower, upper, rate = ranges_and_increments(list(mu), [np.arange(mu.shape[1])] * mu.shape[0])
    return np.stack([lower, upper], axis=1), rate


@dataclass(frozen=True)
class ReducedSystem:
    """The reduced-parameter model: LPV in mu, its LFT, parameter bounds and the encoder.

    Attributes
    ----------
    lpv : PolyLPV
        ``M_hat(mu) = M(W mu + b)`` (eq. (9)), exact.
    encoder : Encoder
        ``mu`` from ``z_bar`` (quasi-LPV simulation).
    W, b : array
        The linear decoder ``rho_hat = W mu + b`` (eq. (12)).
    lft : LFT or None
        The realisation of ``lpv`` (None when not requested).
    mu_bounds : array (m, 2) or None
        ``(lower, upper)`` of each mu over the given trajectories.
    dmu_bound : array (m,) or None
        ``max |mu(k+1) - mu(k)|`` over the given trajectories.
    """

    lpv: PolyLPV
    encoder: Encoder
    W: np.ndarray
    b: np.ndarray
    lft: LFT | None = None
    mu_bounds: np.ndarray | None = None
    dmu_bound: np.ndarray | None = None

    @property
    def delta_size(self) -> int | None:
        """Size of the LFT's Delta (None without an LFT)."""
        return None if self.lft is None else self.lft.size


def build_reduced(lpv: PolyLPV, encoder: Encoder, W, b, *, trajectories=None,
                  realize: bool = False) -> ReducedSystem:
    """Assemble a :class:`ReducedSystem` from a fitted encoder and decoder.

    Parameters
    ----------
    lpv : PolyLPV
        The original l-parameter system.
    encoder : Encoder
    W, b : array
        Decoder ``rho_hat = W mu + b``.
    trajectories : array, shape (batch, N, n + nu), optional
        z_bar trajectories from which the bounds of mu and of its increments are taken.
    realize : bool
        Also realise the reduced LPV as an LFT (``pipeline.lft.realize``).
    """
    reduced = expand_lpv(lpv, W, b)
    mu_bounds = dmu_bound = None
    if trajectories is not None:
        mu_bounds, dmu_bound = trajectory_bounds(encoder(as_finite_array(trajectories, "trajectories")))
    lft = realize_lft(reduced) if realize else None
    return ReducedSystem(reduced, encoder, np.asarray(W, float), np.asarray(b, float), lft,
                         mu_bounds, dmu_bound)
