"""Pairs (reference system, model system) compared by the ErrorGain environment.

A pair simulates both systems from zero initial deviation under the same input and returns, per
segment, the output error ``delta y`` and the disturbance ``d`` that entered (eq. (14)). The
small protocol :class:`ErrorPair` is all that :class:`lftgym.envs.error_gain.ErrorGain` needs:

- ``signal_names``, ``default_bounds``: the signals the pair accepts and their default search box;
  a signal that is not searched is held at 0 (its nominal value); ``initial_values`` and
  ``constant_signals`` (optional) as in :class:`lftgym.envs.signals.Signal`;
- ``draw_noise(rng, horizon)``: the randomness that is not searched (common to a batch);
- ``initial(batch)``, ``advance(state, signals, start, noise)``, ``observe(state)``;
- optionally, for the gradient-based falsifiers (:mod:`lftgym.envs.gradients`):
  ``simulate(d, noise)`` (the whole horizon, keeping what the adjoint needs) and
  ``adjoint(trajectory, cotangent)``, the vector-Jacobian product of the map ``d -> delta y``
  along the trajectory; ``linear`` says whether that map is linear, and ``gradient_cost`` how
  many simulations one forward run plus its adjoint count for (measured by
  ``benchmarks/bench_gradients.py``).

Pairs here: :class:`LTIPair` (two discrete LTI systems, the benchmark with an exact answer) and
:class:`SmallSystemPair` (a small nonlinear system against its linearisation or a polynomial LPV
model simulated quasi-LPV); the UAS pair is in :mod:`lftgym.envs.uas_pair`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lftgym.backend import array_namespace
from lftgym.errors import ConfigError, ShapeError
from lftgym.integrate import rk4_step
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.statespace import StateSpace
from lftgym.systems.small import SmallSystem

Scheduling = Callable[[np.ndarray, np.ndarray], np.ndarray]
#: the imaginary step of the complex-step derivatives (exact to rounding for analytic maps)
_COMPLEX_STEP = 1e-30


@dataclass
class PairSegment:
    """One simulated segment of a pair: ``dy`` (batch, steps, ny), ``d`` (batch, steps, nd),
    ``diverged`` and ``left_envelope`` (batch,) flags; optionally ``valid`` (batch, steps), the
    valid prefix of each row (the envelope as a constraint, :mod:`lftgym.envs.base`), and
    ``reason`` (batch,), why a row's valid prefix ended ("" where it did not)."""

    dy: np.ndarray
    d: np.ndarray
    diverged: np.ndarray
    left_envelope: np.ndarray
    valid: np.ndarray | None = None
    reason: np.ndarray | None = None


@dataclass
class PairTrajectory:
    """A pair simulated over a whole horizon from zero deviation (:meth:`ErrorPair.simulate`).

    ``d`` (batch, N, nd) the input, ``dy`` (batch, N, ny) the output error, ``states`` what the
    adjoint needs (e.g. the per-sample states, or None), ``diverged`` and ``left_envelope``
    (batch,) flags, ``noise`` the unsearched randomness used; ``valid`` (batch, N), where the
    pair marks a valid prefix (then ``d`` and ``dy`` are zero after it), else None, and
    ``reason`` (batch,) why a row's prefix ended ("" where it did not).
    """

    d: np.ndarray
    dy: np.ndarray
    states: Any
    diverged: np.ndarray
    left_envelope: np.ndarray
    noise: Any = None
    valid: np.ndarray | None = None
    reason: np.ndarray | None = None


class ErrorPair(ABC):
    """The protocol of a (reference, model) pair; see the module docstring."""

    signal_names: tuple[str, ...]
    default_bounds: dict[str, tuple[float, float]]
    obs_dim: int
    dt: float
    #: start values of interpolated signals, and the names of run constants (see signals.Signal)
    initial_values: dict[str, float] = {}
    constant_signals: tuple[str, ...] = ()
    #: the parametrisation used when the environment is not told one
    default_interpolation: str = "hold"
    #: whether the map d -> delta y is linear (then power and Lanczos iterations are exact)
    linear: bool = False
    #: simulations one forward run plus its adjoint count for (None: no adjoint)
    gradient_cost: int | None = None

    def simulate(self, d: np.ndarray, noise: Any = None) -> PairTrajectory:
        """Simulate the whole input ``d`` (batch, N, nd) from zero deviation, for :meth:`adjoint`."""
        raise ConfigError(f"{type(self).__name__} has no adjoint; gradients and the power "
                          "iteration need an LTIPair or a SmallSystemPair")

    def adjoint(self, trajectory: PairTrajectory, cotangent: np.ndarray) -> np.ndarray:
        """``(d delta y / d d)^T cotangent`` along ``trajectory``: cotangent (batch, N, ny) of the
        output error -> cotangent (batch, N, nd) of the input."""
        raise ConfigError(f"{type(self).__name__} has no adjoint; gradients and the power "
                          "iteration need an LTIPair or a SmallSystemPair")

    def draw_noise(self, rng: np.random.Generator, horizon: int) -> Any:
        """Unsearched randomness over ``horizon`` samples (none by default)."""
        return None

    @abstractmethod
    def initial(self, batch: int) -> dict[str, np.ndarray]:
        """Zero-deviation initial state of both systems for ``batch`` rows."""

    @abstractmethod
    def advance(self, state: dict[str, np.ndarray], signals: np.ndarray, start: int,
                noise: Any) -> tuple[dict[str, np.ndarray], PairSegment]:
        """Simulate ``signals.shape[1]`` samples from sample index ``start`` (all rows)."""

    @abstractmethod
    def observe(self, state: dict[str, np.ndarray]) -> np.ndarray:
        """Normalised states of both systems, shape (batch, obs_dim)."""


def as_discrete(system, name: str) -> StateSpace:
    """A discrete :class:`StateSpace` from a StateSpace or an ``(A, B, C, D)`` tuple (dt = 1)."""
    if isinstance(system, StateSpace):
        if system.dt is None:
            raise ConfigError(f"the {name} system is continuous; pass system.discretize(dt)")
        return system
    try:
        A, B, C, D = system
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"the {name} system must be a StateSpace or an (A, B, C, D) tuple") from exc
    return StateSpace(A, B, C, D, 1.0)


def _horizon_scale(A: np.ndarray, B: np.ndarray, steps: int = 100) -> np.ndarray:
    """RMS state response to unit white input over ``steps`` samples (finite-horizon Gramian)."""
    W, M = np.zeros_like(A), B.copy()
    with np.errstate(all="ignore"):
        for _ in range(steps):
            W = W + M @ M.T
            M = A @ M
    scale = np.sqrt(np.abs(np.diag(W)))
    return np.where(np.isfinite(scale) & (scale > 1e-12), scale, 1.0)


class LTIPair(ErrorPair):
    """Two discrete LTI systems with the same inputs and outputs, driven by the searched ``d``.

    Both are simulated as one block-diagonal error system
    ``x(k+1) = diag(A_r, A_m) x + [B_r; B_m] d``, ``delta y = [C_r, -C_m] x + (D_r - D_m) d``.

    Parameters
    ----------
    reference, model : StateSpace or (A, B, C, D)
        Discrete-time systems with equal input and output sizes (tuples are taken with dt = 1).
    input_names : sequence of str, optional
        Names of the disturbance channels (default ``d0, d1, ...``).
    divergence_bound : float
        A row whose state exceeds this magnitude is flagged as diverged.
    """

    #: one forward run and one time-reversed (adjoint) run of the same error system
    linear, gradient_cost = True, 2

    def __init__(self, reference, model, *, input_names: Sequence[str] | None = None,
                 divergence_bound: float = 1e8) -> None:
        ref, mod = as_discrete(reference, "reference"), as_discrete(model, "model")
        if ref.nu != mod.nu or ref.ny != mod.ny:
            raise ShapeError(f"the model has {mod.nu} input(s) and {mod.ny} output(s) but the reference "
                             f"has {ref.nu} and {ref.ny}; both must take the same d and give the same y")
        if not np.isclose(ref.dt, mod.dt):
            raise ConfigError(f"reference and model sample times differ: {ref.dt} and {mod.dt}")
        self.reference, self.model, self.dt = ref, mod, float(ref.dt)
        names = tuple(input_names) if input_names is not None else tuple(f"d{i}" for i in range(ref.nu))
        if len(names) != ref.nu:
            raise ConfigError(f"{len(names)} input names for {ref.nu} input channels")
        self.signal_names = names
        self.default_bounds = {n: (-1.0, 1.0) for n in names}
        n = ref.n + mod.n
        self.A = np.zeros((n, n))
        self.A[:ref.n, :ref.n], self.A[ref.n:, ref.n:] = ref.A, mod.A
        self.B = np.vstack([ref.B, mod.B])
        self.C = np.hstack([ref.C, -mod.C])
        self.D = ref.D - mod.D
        self.obs_dim = n
        self.divergence_bound = float(divergence_bound)
        self._scale = _horizon_scale(self.A, self.B)

    def error_system(self) -> StateSpace:
        """The error system from d to delta y as one discrete StateSpace."""
        return StateSpace(self.A, self.B, self.C, self.D, self.dt)

    def initial(self, batch: int) -> dict[str, np.ndarray]:
        return {"x": np.zeros((batch, self.A.shape[0]))}

    def advance(self, state, signals, start, noise):
        x = state["x"]
        steps = signals.shape[1]
        dy = np.empty(signals.shape[:2] + (self.C.shape[0],))
        bd, dd = signals @ self.B.T, signals @ self.D.T
        peak = np.zeros(x.shape[0])
        for k in range(steps):
            dy[:, k] = x @ self.C.T + dd[:, k]
            x = x @ self.A.T + bd[:, k]
            peak = np.maximum(peak, np.max(np.abs(x), axis=1))
        diverged = ~(peak <= self.divergence_bound)
        return {"x": x}, PairSegment(dy, signals, diverged, np.zeros(x.shape[0], dtype=bool))

    def observe(self, state):
        return state["x"] / self._scale

    def simulate(self, d, noise=None):
        _, seg = self.advance(self.initial(d.shape[0]), d, 0, noise)
        return PairTrajectory(d, seg.dy, None, seg.diverged, seg.left_envelope, noise)

    def adjoint(self, trajectory, cotangent):
        """The adjoint (time-reversed) error system: ``lambda(k) = A^T lambda(k+1) + C^T w(k)``,
        ``g(k) = B^T lambda(k+1) + D^T w(k)`` from ``lambda(N) = 0``; exact, no trajectory needed."""
        w = np.asarray(cotangent, dtype=float)
        lam = np.zeros((w.shape[0], self.A.shape[0]))
        g = w @ self.D
        for k in range(w.shape[1] - 1, -1, -1):
            g[:, k] += lam @ self.B
            lam = lam @ self.A + w[:, k] @ self.C
        return g


def default_scheduling(model: PolyLPV, variable_names: Sequence[str]) -> Scheduling:
    """rho = the model's own deviation variables named by ``model.param_names`` (quasi-LPV;
    backend-generic)."""
    names = list(variable_names)
    missing = [p for p in model.param_names if p not in names]
    if missing:
        raise ConfigError(f"the PolyLPV parameters {missing} are not variables of the system "
                          f"{names}; pass scheduling=callable(x_bar, u_bar) -> rho")
    idx = [names.index(p) for p in model.param_names]
    return lambda x, u: array_namespace(x, u).concatenate([x, u], axis=-1)[..., idx]


class SmallSystemPair(ErrorPair):
    """A small nonlinear system (RK4) against its linearisation or a PolyLPV model (quasi-LPV).

    All signals are deviations from the operating point ``(x0, u0)``: the searched signals are the
    input deviations ``u_bar`` (default box: the envelope's input bounds minus ``u0``) and
    ``d = u_bar``. The reference is ``x' = f(x0 + x_bar, u0 + u_bar)`` integrated by RK4 with
    ``substeps`` per sample; the model is ``x_bar(k+1) = A_d x_bar + B_d u_bar`` (ZOH of the
    linearisation, eq. (4)) with ``y_bar = C x_bar + D u_bar``, or a PolyLPV
    ``[x_bar(k+1); y_bar(k)] = M(rho(k)) [x_bar; u_bar]`` with ``rho = scheduling(x_bar, u_bar)``
    computed from the model's own state. Outputs ``y_bar = h(x, u) - h(x0, u0)`` are compared; a
    PolyLPV without output rows (ny = 0) is compared on the state (``y = x_bar`` for both).

    Parameters
    ----------
    system : SmallSystem
    model : "linear" or PolyLPV
    scheduling : callable, optional
        ``(x_bar, u_bar) -> rho``; default: the deviations named by the PolyLPV's ``param_names``.
    dt : float
        Sample time.
    substeps : int
        RK4 steps per sample for the reference.
    divergence_factor : float
        A row whose state deviation exceeds this many envelope widths is flagged as diverged.
    """

    def __init__(self, system: SmallSystem, *, model: str | PolyLPV = "linear",
                 scheduling: Scheduling | None = None, dt: float = 0.05, substeps: int = 4,
                 divergence_factor: float = 1e3) -> None:
        sys_ = system.system
        self.small, self.dt, self.substeps = system, float(dt), int(substeps)
        if not self.dt > 0 or self.substeps < 1:
            raise ConfigError(f"need dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
        self.x0, self.u0 = np.asarray(system.x0, float), np.asarray(system.u0, float)
        self.y0 = np.asarray(sys_.h(self.x0, self.u0), float)
        env = system.envelope
        self.signal_names = sys_.input_names
        bounds = env.bounds()
        self.default_bounds = {n: (bounds[n][0] - u0, bounds[n][1] - u0)
                               for n, u0 in zip(sys_.input_names, self.u0)}
        self.compare_state = False
        if isinstance(model, str):
            if model != "linear":
                raise ConfigError(f"unknown model {model!r}; use 'linear' or a PolyLPV")
            lin = linearize(sys_, self.x0, self.u0).discretize(self.dt)
            self._model_step = lambda x, u: (x @ lin.A.T + u @ lin.B.T, x @ lin.C.T + u @ lin.D.T)
        elif isinstance(model, PolyLPV):
            if model.nx != sys_.n or model.nu != sys_.nu:
                raise ShapeError(f"the PolyLPV has nx={model.nx}, nu={model.nu} but the system has "
                                 f"n={sys_.n}, nu={sys_.nu}")
            if model.ny not in (0, sys_.ny):
                raise ShapeError(f"the PolyLPV has {model.ny} outputs but the system has {sys_.ny}; "
                                 "give it the system's outputs or none (then states are compared)")
            self.compare_state = model.ny == 0
            rho = scheduling or default_scheduling(model, sys_.variable_names)
            self._model_step = lambda x, u: model.step(x, u, rho(x, u))
        else:
            raise ConfigError(f"model must be 'linear' or a PolyLPV, got {type(model).__name__}")
        xi = env.index(sys_.state_names)
        self._half = np.maximum(0.5 * env.width[xi], 1e-12)
        self._limit = divergence_factor * 2.0 * self._half
        self._env_idx = env.index(sys_.variable_names)
        self.obs_dim = 2 * sys_.n

    def _f(self, x, u):
        return self.small.system.f(self.x0 + x, self.u0 + u)

    def step(self, xr: np.ndarray, xm: np.ndarray, u: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sample of both systems: ``(x_ref(k+1), x_mod(k+1), delta y(k))``.

        The one code path of the pair's physics: :meth:`advance` loops over it and
        :meth:`adjoint` differentiates it by complex step, so it must stay complex-safe (the
        small systems' ``f`` and ``h``, RK4 and the PolyLPV step are; a user ``scheduling``
        must be too).
        """
        sys_ = self.small.system
        xm_next, ym = self._model_step(xm, u)
        yr = xr if self.compare_state else sys_.h(self.x0 + xr, self.u0 + u) - self.y0
        dy = yr - (xm if self.compare_state else ym)
        return rk4_step(self._f, xr, u, self.dt, self.substeps), xm_next, dy

    def initial(self, batch: int) -> dict[str, np.ndarray]:
        n = self.small.system.n
        return {"x_ref": np.zeros((batch, n)), "x_mod": np.zeros((batch, n))}

    def advance(self, state, signals, start, noise):
        return self._run(state, signals, None)

    def _run(self, state, signals, states: np.ndarray | None):
        """Simulate ``signals``; store the states before each sample in ``states`` if given."""
        sys_, env = self.small.system, self.small.envelope
        xr, xm = state["x_ref"], state["x_mod"]
        batch, steps = signals.shape[:2]
        dy = np.empty((batch, steps, sys_.n if self.compare_state else sys_.ny))
        peak = np.zeros(batch)
        left = np.zeros(batch, dtype=bool)
        lower, upper = env.lower[self._env_idx], env.upper[self._env_idx]
        for k in range(steps):
            u = signals[:, k]
            if states is not None:
                states[:, k] = np.concatenate([xr, xm], axis=1)
            z = np.concatenate([self.x0 + xr, self.u0 + u], axis=1)
            left |= np.any((z < lower) | (z > upper), axis=1)
            xr, xm, dy[:, k] = self.step(xr, xm, u)
            peak = np.maximum(peak, np.max(np.maximum(np.abs(xr), np.abs(xm)) / self._limit, axis=1))
        diverged = ~(peak <= 1.0)
        return {"x_ref": xr, "x_mod": xm}, PairSegment(dy, signals, diverged, left)

    @property
    def gradient_cost(self) -> int:
        """Forward run, ``2 n + nu`` complex-step directions of the step map and the reverse
        recursion, each counted as one simulation (``benchmarks/bench_gradients.py`` measures it)."""
        return 2 + 2 * self.small.system.n + self.small.system.nu

    def simulate(self, d, noise=None):
        d = np.asarray(d, dtype=float)
        states = np.empty(d.shape[:2] + (2 * self.small.system.n,))
        _, seg = self._run(self.initial(d.shape[0]), d, states)
        return PairTrajectory(d, seg.dy, states, seg.diverged, seg.left_envelope, noise)

    def adjoint(self, trajectory, cotangent):
        """Reverse recursion through the Jacobians of :meth:`step`, each taken by complex step
        (exact to rounding) at the stored states: ``g(k) = F_u^T lambda(k+1) + H_u^T w(k)``,
        ``lambda(k) = F_x^T lambda(k+1) + H_x^T w(k)`` from ``lambda(N) = 0``."""
        n, nu = self.small.system.n, self.small.system.nu
        w = np.asarray(cotangent, dtype=float)
        d, states = trajectory.d, trajectory.states
        batch, steps = d.shape[:2]
        m = 2 * n + nu
        probe = 1j * _COMPLEX_STEP * np.eye(m)
        lam = np.zeros((batch, 2 * n))
        g = np.empty((batch, steps, nu))
        for k in range(steps - 1, -1, -1):
            z = (np.concatenate([states[:, k], d[:, k]], axis=1)[:, None, :] + probe).reshape(-1, m)
            xr, xm, dy = self.step(z[:, :n], z[:, n:2 * n], z[:, 2 * n:])
            jac = np.concatenate([xr, xm, dy], axis=1).imag.reshape(batch, m, -1) / _COMPLEX_STEP
            cot = np.einsum("bjo,bo->bj", jac, np.concatenate([lam, w[:, k]], axis=1))
            lam, g[:, k] = cot[:, :2 * n], cot[:, 2 * n:]
        return g

    def observe(self, state):
        return np.concatenate([state["x_ref"] / self._half, state["x_mod"] / self._half], axis=1)
