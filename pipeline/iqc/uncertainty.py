"""Descriptions of the uncertain blocks, the disturbance signals and the performance measure.

These are plain validated settings; the multipliers that go with them live in
:mod:`pipeline.iqc.multipliers`. Every description is a frozen dataclass with keyword
arguments, checked on construction, so a bad value fails where it is written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from lftgym.errors import ConfigError


def _finite(value, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(out):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return out


def _pole(value, name: str) -> float:
    p = _finite(value, name)
    if not abs(p) < 1.0:
        raise ConfigError(f"{name} must lie strictly inside the unit circle (|p| < 1), got {p}")
    return p


def _length(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _channels(value, name: str) -> tuple[int, ...] | None:
    if value is None:
        return None
    out = tuple(int(c) for c in value)
    if any(c < 0 for c in out) or len(set(out)) != len(out):
        raise ConfigError(f"{name} must be distinct non-negative channel indices, got {list(value)}")
    return out


@dataclass(frozen=True)
class SLTV:
    """A static linear time-varying parameter block ``rho(k) I_r`` with ``a <= rho(k) <= b``.

    Parameters
    ----------
    bounds : (float, float)
        The range ``[a, b]`` of the parameter.
    rate : float or None
        Bound ``nu >= 0`` on the increment, ``|rho(k+1) - rho(k)| <= nu``. None: arbitrarily fast
        variation (static D-G scaling). ``0`` means a constant (unknown) parameter.
    basis_length : int
        Length L of the basis ``psi = col(1, 1/(z-p), ..., 1/(z-p)^(L-1))`` of the rate-bounded
        multiplier (ignored when ``rate`` is None; L = 1 gives the D-G scaling again).
    pole : float
        The basis pole p, ``|p| < 1``.
    poles : sequence of float, optional
        Distinct real poles ``p_1..p_n`` inside the unit circle: the basis
        ``psi = col(1, 1/(z-p_1), ..., 1/(z-p_n))`` instead of the chain (``basis_length`` and
        ``pole`` are then ignored; the length is ``n + 1``).
    """

    bounds: tuple[float, float]
    rate: float | None = None
    basis_length: int = 2
    pole: float = -0.5
    poles: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if len(tuple(self.bounds)) != 2:
            raise ConfigError(f"SLTV bounds must be a pair (a, b), got {self.bounds!r}")
        a, b = (_finite(v, "SLTV bound") for v in self.bounds)
        if a > b:
            raise ConfigError(f"SLTV bounds must satisfy a <= b, got a = {a} > b = {b}")
        object.__setattr__(self, "bounds", (a, b))
        if self.rate is not None:
            nu = _finite(self.rate, "SLTV rate")
            if nu < 0:
                raise ConfigError(f"the SLTV rate bound must be non-negative, got {nu}")
            object.__setattr__(self, "rate", nu)
        object.__setattr__(self, "basis_length", _length(self.basis_length, "SLTV basis_length"))
        object.__setattr__(self, "pole", _pole(self.pole, "SLTV pole"))
        if self.poles is not None:
            poles = tuple(_pole(q, "SLTV pole") for q in self.poles)
            if not poles or len(set(poles)) != len(poles):
                raise ConfigError(f"SLTV poles must be distinct and at least one, got {self.poles!r}")
            object.__setattr__(self, "poles", poles)

    @property
    def length(self) -> int:
        """Length of the multiplier's basis: ``len(poles) + 1``, else ``basis_length``."""
        return self.basis_length if self.poles is None else len(self.poles) + 1

    @property
    def center(self) -> float:
        """Midpoint ``(a + b) / 2`` of the bounds."""
        return 0.5 * (self.bounds[0] + self.bounds[1])

    @property
    def radius(self) -> float:
        """Half-width ``(b - a) / 2`` of the bounds."""
        return 0.5 * (self.bounds[1] - self.bounds[0])


@dataclass(frozen=True)
class NormBounded:
    """A norm-bounded block ``Delta_E`` with ``||Delta_E|| <= beta`` (l2-induced norm).

    Parameters
    ----------
    beta : float
        The bound, ``beta >= 0``.
    nonlinear : bool
        True: ``Delta_E`` may be any causal, possibly nonlinear, time-varying operator with
        l2 gain at most beta (static multiplier ``diag(beta^2 x I, -x I)``, ``x >= 0``).
        False: ``Delta_E`` is LTI with ``||Delta_E||_inf <= beta`` (dynamic multiplier
        ``x(z) = psi^* X psi >= 0`` on the unit circle).
    basis_length, pole : int, float
        Basis ``col(1, 1/(z-p), ...)`` of the LTI multiplier (ignored when nonlinear).
    shape : (rows, cols) or None
        For a rectangular ``Delta_E`` (rows outputs ``vartheta``, cols inputs ``varphi``) stored
        in a square LFT block of size ``max(rows, cols)``: only the first ``rows`` vartheta and
        first ``cols`` varphi channels of the block are used, the others are the zero padding
        (a padded vartheta channel carries zero and is removed, which is exact).
    """

    beta: float
    nonlinear: bool = True
    basis_length: int = 1
    pole: float = -0.5
    shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        beta = _finite(self.beta, "NormBounded beta")
        if beta < 0:
            raise ConfigError(f"NormBounded beta must be non-negative, got {beta}")
        object.__setattr__(self, "beta", beta)
        object.__setattr__(self, "basis_length", _length(self.basis_length, "NormBounded basis_length"))
        object.__setattr__(self, "pole", _pole(self.pole, "NormBounded pole"))
        if self.shape is not None:
            rows, cols = (_length(v, "NormBounded shape entry") for v in self.shape)
            object.__setattr__(self, "shape", (rows, cols))


@dataclass(frozen=True)
class BandedWhite:
    """Disturbance channels that are white within the band ``[-omega, omega]`` (a signal IQC).

    The set of signals described: each channel ``d_j`` is an l2 signal whose energy spectrum
    ``|d_j(e^{iw})|^2`` is constant on ``|w| <= omega`` and zero outside. For any real
    multiplier ``pi_j(w) = 2 x_0 + 2 sum_i x_i Re 1/(e^{iw} - p_i)`` with
    ``int_0^omega pi_j(w) dw >= 0`` such a signal satisfies
    ``int_{-pi}^{pi} pi_j(w) |d_j(e^{iw})|^2 dw = s_j int_{-omega}^{omega} pi_j(w) dw >= 0``:
    an IQC with no sign condition on ``pi_j`` outside the band (iqcToolbox's
    ``MultiplierBandedWhite``). Each channel gets its own multiplier.

    Parameters
    ----------
    channels : sequence of int
        Input channels of the LFT (indices into ``u``); they must be performance inputs.
    omega : float
        Band edge, ``0 < omega <= pi`` (rad/sample).
    poles : sequence of float
        Distinct real basis poles inside the unit circle.
    """

    channels: Sequence[int]
    omega: float = 2.0 * math.pi / 3.0
    poles: Sequence[float] = (-0.9, 0.9)

    def __post_init__(self) -> None:
        channels = _channels(self.channels, "BandedWhite channels")
        if not channels:
            raise ConfigError("BandedWhite needs at least one channel")
        object.__setattr__(self, "channels", channels)
        omega = _finite(self.omega, "BandedWhite omega")
        if not 0.0 < omega <= math.pi:
            raise ConfigError(f"BandedWhite omega must lie in (0, pi], got {omega}")
        object.__setattr__(self, "omega", omega)
        poles = tuple(_pole(p, "BandedWhite pole") for p in self.poles)
        if len(set(poles)) != len(poles):
            raise ConfigError(f"BandedWhite poles must be distinct, got {poles}")
        object.__setattr__(self, "poles", poles)


@dataclass(frozen=True)
class L2Gain:
    """The l2 gain from the chosen inputs ``u[inputs]`` to the chosen outputs ``y[outputs]``.

    None selects all channels. Inputs not chosen are held at zero.
    """

    inputs: Sequence[int] | None = None
    outputs: Sequence[int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", _channels(self.inputs, "L2Gain inputs"))
        object.__setattr__(self, "outputs", _channels(self.outputs, "L2Gain outputs"))

    def resolve(self, nu: int, ny: int) -> tuple[list[int], list[int]]:
        """The input and output indices for an LFT with ``nu`` inputs and ``ny`` outputs."""
        inputs = list(range(nu)) if self.inputs is None else list(self.inputs)
        outputs = list(range(ny)) if self.outputs is None else list(self.outputs)
        for kind, chosen, n in (("input", inputs, nu), ("output", outputs, ny)):
            bad = [c for c in chosen if c >= n]
            if bad:
                raise ConfigError(f"performance {kind} channel(s) {bad} do not exist: the LFT has "
                                  f"{n} {kind}s (indices 0..{n - 1})")
        if not inputs or not outputs:
            raise ConfigError("the performance measure needs at least one input and one output")
        return inputs, outputs
