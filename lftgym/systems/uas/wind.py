"""Wind: steady inertial wind plus Dryden turbulence (MIL-F-8785C form, Beard & McLain ch. 4).

The gusts ``(u_g, v_g, w_g)`` are in body axes and come from three filters driven by white noise:

- ``H_u(s) = sigma_u sqrt(2 Va / (pi L_u)) / (s + Va / L_u)``
- ``H_v(s) = sigma_v sqrt(3 Va / (pi L_v)) (s + Va / (sqrt(3) L_v)) / (s + Va / L_v)^2``
- ``H_w(s)`` likewise with ``sigma_w``, ``L_w``.

Noise convention: with the ``pi`` inside the gains, the stated sigmas are the gust standard
deviations when the driving white noise has intensity ``pi`` (``E[e(t) e(s)^T] = pi I delta(t - s)``).
White noise of unit intensity would give variances ``sigma^2 / pi``. :class:`DiscreteDryden` uses
intensity ``pi`` (:data:`NOISE_INTENSITY`), so its unit normal samples reproduce ``sigma^2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from lftgym.errors import ConfigError
from lftgym.statespace import StateSpace, van_loan

NOISE_INTENSITY = np.pi


@dataclass(frozen=True, kw_only=True)
class DrydenParams:
    """Turbulence scale lengths (m) and intensities (m/s) of the Dryden model."""

    L_u: float
    L_v: float
    L_w: float
    sigma_u: float
    sigma_v: float
    sigma_w: float

    def __post_init__(self) -> None:
        for name in ("L_u", "L_v", "L_w"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"DrydenParams.{name} must be positive, got {getattr(self, name)}")
        for name in ("sigma_u", "sigma_v", "sigma_w"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"DrydenParams.{name} must be non-negative, got {getattr(self, name)}")

    @property
    def sigmas(self) -> np.ndarray:
        """``[sigma_u, sigma_v, sigma_w]``."""
        return np.array([self.sigma_u, self.sigma_v, self.sigma_w])


#: Low-altitude Dryden parameters (Beard & McLain, table 4.1).
DRYDEN_INTENSITIES: dict[str, DrydenParams] = {
    "light": DrydenParams(L_u=200.0, L_v=200.0, L_w=50.0, sigma_u=1.06, sigma_v=1.06, sigma_w=0.7),
    "moderate": DrydenParams(L_u=200.0, L_v=200.0, L_w=50.0, sigma_u=2.12, sigma_v=2.12, sigma_w=1.4),
}


def dryden_params(intensity: str | DrydenParams) -> DrydenParams:
    """Look up a named intensity (``"light"``, ``"moderate"``) or pass a :class:`DrydenParams` through."""
    if isinstance(intensity, DrydenParams):
        return intensity
    if intensity not in DRYDEN_INTENSITIES:
        raise ConfigError(f"unknown turbulence intensity {intensity!r}; use one of "
                          f"{sorted(DRYDEN_INTENSITIES)} or a DrydenParams")
    return DRYDEN_INTENSITIES[intensity]


def dryden_filter(airspeed: float, intensity: str | DrydenParams = "light") -> StateSpace:
    """The three Dryden filters as one continuous state space (5 states: 1 + 2 + 2).

    Inputs: three white-noise channels (intensity :data:`NOISE_INTENSITY` = pi for the gusts to
    have the standard deviations ``sigma``; see the module docstring). Outputs: body gusts
    ``(u_g, v_g, w_g)``. The second-order filters are in controllable canonical form:
    ``z1' = z2``, ``z2' = -a^2 z1 - 2 a z2 + e``, ``y = K (a / sqrt(3) z1 + z2)`` with ``a = Va / L``.

    Parameters
    ----------
    airspeed : float
        Airspeed Va (m/s) at which the filters are evaluated (held constant).
    intensity : str or DrydenParams
        ``"light"``, ``"moderate"`` or explicit parameters.
    """
    if not (np.isfinite(airspeed) and airspeed > 0):
        raise ConfigError(f"the Dryden airspeed must be positive and finite (m/s), got {airspeed!r}")
    par = dryden_params(intensity)
    va = float(airspeed)
    A = np.zeros((5, 5))
    B = np.zeros((5, 3))
    C = np.zeros((3, 5))
    a_u = va / par.L_u
    A[0, 0] = -a_u
    B[0, 0] = 1.0
    C[0, 0] = par.sigma_u * np.sqrt(2.0 * va / (np.pi * par.L_u))
    for row, (length, sigma) in enumerate(((par.L_v, par.sigma_v), (par.L_w, par.sigma_w)), start=1):
        i = 2 * row - 1
        a = va / length
        gain = sigma * np.sqrt(3.0 * va / (np.pi * length))
        A[i, i + 1] = 1.0
        A[i + 1, i] = -a * a
        A[i + 1, i + 1] = -2.0 * a
        B[i + 1, row] = 1.0
        C[row, i] = gain * a / np.sqrt(3.0)
        C[row, i + 1] = gain
    return StateSpace(A, B, C, np.zeros((3, 3)))


class DiscreteDryden:
    """Exact discretisation of the Dryden filters at sample time ``dt``, driven by unit normals.

    ``x(k+1) = Ad x(k) + Bd_noise e(k)``, ``e(k) ~ N(0, I_5)``, gust ``y(k) = C x(k)``:
    ``Ad = e^{A dt}`` and ``Bd_noise Bd_noise^T = Q_d``, the Van Loan covariance of the continuous
    filters driven by white noise of intensity pi, so the sampled gusts have exactly the
    statistics (and the stationary variances ``sigma^2``) of the continuous process at the samples.

    Parameters
    ----------
    airspeed : float
        Airspeed (m/s).
    dt : float
        Sample time (s).
    intensity : str or DrydenParams

    Attributes
    ----------
    Ad : array (5, 5)
    Bd_noise : array (5, 5), lower triangular
    C : array (3, 5)
    continuous : StateSpace
        The continuous filters of :func:`dryden_filter`.
    params : DrydenParams
    """

    n_states = 5
    n_noise = 5

    def __init__(self, *, airspeed: float, dt: float, intensity: str | DrydenParams = "light") -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"the sample time must be positive and finite, got {dt!r}")
        self.params = dryden_params(intensity)
        self.airspeed = float(airspeed)
        self.dt = float(dt)
        self.continuous = dryden_filter(airspeed, self.params)
        B = self.continuous.B
        self.Ad, qd = van_loan(self.continuous.A, NOISE_INTENSITY * B @ B.T, dt)
        self.Bd_noise = _sqrt_factor(qd)
        self.C = self.continuous.C

    def stationary_covariance(self) -> np.ndarray:
        """Stationary state covariance P = Ad P Ad^T + Bd_noise Bd_noise^T (discrete Lyapunov)."""
        return solve_discrete_lyapunov(self.Ad, self.Bd_noise @ self.Bd_noise.T)

    def stationary_state(self, rng: np.random.Generator, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Filter states drawn from the stationary distribution, shape ``shape + (5,)``."""
        factor = _sqrt_factor(self.stationary_covariance())
        return rng.standard_normal(tuple(shape) + (self.n_states,)) @ factor.T

    def gust(self, state) -> np.ndarray:
        """Body-axis gusts ``C x`` of a batch of filter states, shape ``(..., 3)``."""
        return state @ self.C.T

    def step(self, state, noise) -> np.ndarray:
        """One step of a batch: ``x(k+1) = Ad x(k) + Bd_noise e(k)``, arrays of shape ``(..., 5)``."""
        return state @ self.Ad.T + noise @ self.Bd_noise.T

    def simulate(self, noise, x0=None) -> np.ndarray:
        """Gust histories ``y(0..N-1)`` for noise sequences ``e`` of shape ``(..., N, 5)``."""
        noise = np.asarray(noise, dtype=float)
        if noise.ndim < 2 or noise.shape[-1] != self.n_noise:
            raise ConfigError(f"noise must have shape (..., N, {self.n_noise}), got {noise.shape}")
        state = np.zeros(noise.shape[:-2] + (self.n_states,)) if x0 is None else np.asarray(x0, float)
        gusts = np.empty(noise.shape[:-1] + (3,))
        driven = noise @ self.Bd_noise.T
        for k in range(noise.shape[-2]):
            gusts[..., k, :] = state @ self.C.T
            state = state @ self.Ad.T + driven[..., k, :]
        return gusts


def _sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """A factor L with L L^T = cov: Cholesky, or a symmetric eigen-factor if cov is singular."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
        return vectors * np.sqrt(np.clip(values, 0.0, None))
