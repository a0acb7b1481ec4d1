"""What is system-specific in the study: the UAS case (closed loop) and the small-system case (open loop).

A case knows its nonlinear system, envelope, operating point and sample time, how to gather the
coverage data (Section VI-2), which falsification environments measure ``Delta_E`` (eq. (14)) and
the system's own gain (the upper end of the sandwich), and how the model's LFT becomes the LFT the
IQC analysis sees (performance channel and signal IQCs).

- :class:`UASCase`: the fixed-wing UAS. Coverage by an agent on the ``Coverage`` env; ``Delta_E``
  with the ``UASPair`` (nonlinear closed loop against the model closed loop); closed-loop LFT
  ``feedback(EOM LFT, loop.linear_interconnection())`` from the disturbance d (18 channels) to
  x_bar, with a banded white noise IQC on the 12 sensor-noise channels.
- :class:`SmallCase`: a small damped system of :mod:`lftgym.systems.small` in open loop
  (disturbance = input deviation, output = h); coverage from a seeded batch of random
  piecewise-constant input trajectories from random initial states; ``Delta_E`` with the
  ``SmallSystemPair``; the IQC sees the model's LFT from u to y.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lftgym.envelope import Envelope
from lftgym.envs import ErrorGain
from lftgym.envs.pairs import SmallSystemPair
from lftgym.errors import ConfigError
from lftgym.integrate import rk4_step
from lftgym.lft import LFT
from lftgym.polylpv import PolyLPV
from lftgym.system import NonlinearSystem
from lftgym.systems.small import SmallSystem
from pipeline.config import CoverageConfig, EnvelopeConfig, ErrorGainConfig, StudyConfig
from pipeline.interconnect import feedback

#: ``model`` of an error environment: "linear" (m = 0) or a PolyLPV with its scheduling map
Model = str | tuple[PolyLPV, Callable[[np.ndarray, np.ndarray], np.ndarray] | None]


@dataclass
class CoverageData:
    """The simulation database after the search: per run its in-envelope samples and spread.

    Attributes
    ----------
    runs : list of arrays (n_i, n + nu)
        ``z_bar = [x_bar; u_bar]`` samples of each run inside the envelope, in time order.
    unit : list of arrays (n_i, d)
        The same samples as envelope variables normalised to the unit cube.
    spreads : array (n_runs,)
        Spread V_i of each run.
    curve : array or None
        Best spread so far per simulation of the search (None for random runs).
    n_simulations : int
        Simulations spent (search plus replay).
    method : str
        How the runs were produced.
    """

    runs: list[np.ndarray]
    unit: list[np.ndarray]
    spreads: np.ndarray
    curve: np.ndarray | None
    n_simulations: int
    method: str
    extras: dict = field(default_factory=dict)


def apply_envelope(envelope: Envelope, cfg: EnvelopeConfig) -> Envelope:
    """``envelope`` with the bounds of ``cfg.names`` replaced by ``cfg.lower`` / ``cfg.upper``."""
    if not (len(cfg.names) == len(cfg.lower) == len(cfg.upper)):
        raise ConfigError(f"envelope.names, envelope.lower and envelope.upper must have equal lengths, "
                          f"got {len(cfg.names)}, {len(cfg.lower)}, {len(cfg.upper)}")
    bounds = envelope.bounds()
    unknown = [n for n in cfg.names if n not in bounds]
    if unknown:
        raise ConfigError(f"envelope.names {unknown} are not envelope variables {list(bounds)}")
    for name, lo, hi in zip(cfg.names, cfg.lower, cfg.upper):
        bounds[name] = (lo, hi)
    return Envelope(bounds)


def zero_model(nx: int, nu: int, ny: int) -> PolyLPV:
    """The zero system (state and output stay 0): against it, ``delta y`` is the reference's own y."""
    return PolyLPV((), {(): np.zeros((nx + ny, nx + nu))}, nx, nu)


def state_space_lft(nominal: np.ndarray, nx: int, nu: int, dt: float) -> LFT:
    """The LTI model ``[x(k+1); y] = nominal [x; u]`` as an LFT without Delta blocks (m = 0)."""
    return LFT(nominal, nx, {}, nu, nominal.shape[0] - nx, dt=dt)


def _model_kwargs(model: Model) -> dict[str, Any]:
    if isinstance(model, str):
        return {"model": model}
    lpv, scheduling = model
    return {"model": lpv, "scheduling": scheduling}


class Case(ABC):
    """Common interface of the study's cases (see the module docstring)."""

    name: str
    system: NonlinearSystem
    envelope: Envelope
    x0: np.ndarray
    u0: np.ndarray
    dt: float
    default_order: Sequence[str] | str
    #: disturbance channels with a banded white noise IQC
    white_channels: tuple[int, ...] = ()

    def settings(self) -> dict[str, Any]:
        """What identifies the case in the cache keys."""
        return {"name": self.name, "dt": self.dt, "envelope": self.envelope.bounds(),
                "x0": self.x0, "u0": self.u0}

    @abstractmethod
    def coverage(self, cfg: CoverageConfig) -> CoverageData:
        """Simulation database for the CFNN: runs with their in-envelope samples and spreads."""

    @abstractmethod
    def error_env(self, model: Model, cfg: ErrorGainConfig) -> ErrorGain:
        """ErrorGain env of the system against ``model`` (eq. (14))."""

    def gain_env(self, cfg: ErrorGainConfig) -> ErrorGain:
        """Falsification env of the nonlinear system's own gain ``||y|| / ||d||``."""
        zero = zero_model(self.system.n, self.system.nu, self.performance_outputs)
        return self.error_env((zero, None), cfg)

    performance_outputs: int

    @abstractmethod
    def closed_loop(self, lft: LFT) -> LFT:
        """The LFT the IQC analysis sees, from the model's LFT."""


class UASCase(Case):
    """The fixed-wing UAS in closed loop (see the module docstring)."""

    def __init__(self, config: StudyConfig) -> None:
        from lftgym.systems.uas import eom, trim
        from lftgym.systems.uas.envelope import default_envelope
        cfg = config.system
        self.name = "uas"
        self.airspeed, self.turbulence = cfg.airspeed, cfg.turbulence
        self.dt = 0.02 if cfg.dt is None else cfg.dt
        self.system = eom()
        condition = trim(cfg.airspeed)
        self.x0, self.u0 = condition.x, condition.u
        self.envelope = apply_envelope(default_envelope(), config.envelope)
        self.default_order = ["u", "v", "w"]
        self.performance_outputs = 12

    @functools.cached_property
    def loop(self):
        """The closed loop (built on first use: a run served from the cache does not need it)."""
        from lftgym.systems.uas import ClosedLoop
        return ClosedLoop(airspeed=self.airspeed, dt=self.dt, turbulence=self.turbulence)

    @property
    def white_channels(self) -> tuple[int, ...]:
        """The sensor-noise channels of d."""
        return tuple(i for i, n in enumerate(self.loop.disturbance_names) if n.startswith("noise_"))

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "airspeed": self.airspeed, "turbulence": self.turbulence}

    def coverage(self, cfg: CoverageConfig) -> CoverageData:
        """Falsification with the Coverage env and ``cfg.agent``; the best runs replayed for samples."""
        import agents
        from lftgym.envs import Coverage
        from lftgym.envs.uas_pair import uas_absolute, uas_envelope_columns
        env = Coverage(n_segments=cfg.n_segments, segment_steps=cfg.segment_steps, airspeed=self.airspeed,
                       dt=self.dt, turbulence=self.turbulence, envelope=self.envelope,
                       initial_fraction=cfg.initial_fraction, noise_seed=cfg.seed)
        result = agents.make(cfg.agent).run(env, cfg.budget, seed=cfg.seed)
        order = np.argsort(-result.objectives, kind="stable")[:cfg.database]
        params = np.array([result.evaluations[i].params for i in order])
        spreads, infos = env.evaluate(params, return_info=True)
        cols = uas_envelope_columns(self.envelope)
        runs, unit = [], []
        for info in infos:
            samples = info.get("samples") or {"x_bar": np.zeros((0, 12)), "u_bar": np.zeros((0, 6))}
            x_bar, u_bar = samples["x_bar"], samples["u_bar"]
            runs.append(np.concatenate([x_bar, u_bar], axis=1))
            unit.append(self.envelope.normalise(uas_absolute(self.loop, x_bar, u_bar, cols)))
        return CoverageData(runs, unit, np.asarray(spreads, float), result.curve, result.n_simulations
                            + len(params), f"{cfg.agent} on Coverage-v0",
                            {"best_spread": result.best_objective})

    def _signals(self, cfg: ErrorGainConfig) -> dict[str, tuple[float, float]]:
        from lftgym.envs.uas_pair import UAS_BOUNDS
        names = ["wind_n", "wind_e", "wind_d"] if cfg.signals is None else list(cfg.signals)
        unknown = [n for n in names if n not in UAS_BOUNDS]
        if unknown:
            raise ConfigError(f"error_gain.signals {unknown} are not UAS signals {list(UAS_BOUNDS)}")
        return {n: UAS_BOUNDS[n] for n in names}

    def error_env(self, model: Model, cfg: ErrorGainConfig) -> ErrorGain:
        from lftgym.envs import UASPair
        pair = UASPair(airspeed=self.airspeed, dt=self.dt, turbulence=self.turbulence,
                       envelope=self.envelope, **_model_kwargs(model))
        return ErrorGain(pair=pair, n_segments=cfg.n_segments, segment_steps=cfg.segment_steps,
                         signals=self._signals(cfg), noise_seed=cfg.seed)

    def closed_loop(self, lft: LFT) -> LFT:
        """``feedback(EOM LFT, loop.linear_interconnection())``: from d (18) to x_bar (12)."""
        return feedback(lft, self.loop.linear_interconnection())


class SmallCase(Case):
    """A small damped system in open loop (see the module docstring)."""

    def __init__(self, config: StudyConfig, small: SmallSystem | None = None) -> None:
        from lftgym.systems import small as smalls
        cfg = config.system
        if small is None:
            makers = {"pendulum": smalls.pendulum, "duffing": smalls.duffing}
            if cfg.name not in makers:
                raise ConfigError(f"unknown small system {cfg.name!r}; use one of {sorted(makers)}")
            small = makers[cfg.name]()
        self.name = small.system.name
        self.dt = 0.05 if cfg.dt is None else cfg.dt
        self.system = small.system
        self.x0, self.u0 = np.asarray(small.x0, float), np.asarray(small.u0, float)
        self.envelope = apply_envelope(small.envelope, config.envelope)
        self.small = SmallSystem(small.system, self.envelope, self.x0, self.u0)
        self.default_order = "auto"
        self.performance_outputs = small.system.ny

    def coverage(self, cfg: CoverageConfig) -> CoverageData:
        """Random piecewise-constant inputs from random initial states, one vectorised batch.

        Initial deviations uniform in ``initial_fraction`` of the envelope about the operating
        point; input deviations uniform in the envelope's input bounds, held over each of the
        ``n_segments`` segments. The spread V_i is the Coverage env's: the squared state deviations
        normalised by the envelope widths, summed over the samples inside the envelope.
        """
        sys_, env = self.system, self.envelope
        rng = np.random.default_rng(cfg.seed)
        n, steps = cfg.budget, cfg.n_segments * cfg.segment_steps
        bounds = env.bounds()
        xl = np.array([bounds[s][0] for s in sys_.state_names]) - self.x0
        xu = np.array([bounds[s][1] for s in sys_.state_names]) - self.x0
        ul = np.array([bounds[s][0] for s in sys_.input_names]) - self.u0
        uu = np.array([bounds[s][1] for s in sys_.input_names]) - self.u0
        x = rng.uniform(cfg.initial_fraction * xl, cfg.initial_fraction * xu, (n, sys_.n))
        levels = rng.uniform(ul, uu, (n, cfg.n_segments, sys_.nu))
        u = np.repeat(levels, cfg.segment_steps, axis=1)
        z = np.empty((n, steps, sys_.n + sys_.nu))
        f = lambda xb, ub: sys_.f(self.x0 + xb, self.u0 + ub)  # noqa: E731
        with np.errstate(all="ignore"):
            for k in range(steps):
                z[:, k] = np.concatenate([x, u[:, k]], axis=1)
                x = rk4_step(f, x, u[:, k], self.dt, 4)
        absolute = np.concatenate([self.x0, self.u0]) + z
        points = env.select(absolute, sys_.variable_names)
        inside = np.all(np.isfinite(points), axis=-1) & env.contains(np.nan_to_num(points))
        width = np.maximum(np.array([bounds[s][1] - bounds[s][0] for s in sys_.state_names]), 1e-12)
        spread = np.where(inside, np.sum((z[..., :sys_.n] / width) ** 2, axis=-1), 0.0).sum(axis=1)
        runs = [z[i][inside[i]] for i in range(n)]
        unit = [env.normalise(points[i][inside[i]]) for i in range(n)]
        return CoverageData(runs, unit, spread, None, n, "random piecewise-constant inputs")

    def error_env(self, model: Model, cfg: ErrorGainConfig) -> ErrorGain:
        pair = SmallSystemPair(self.small, dt=self.dt, **_model_kwargs(model))
        signals = None
        if cfg.signals is not None:
            unknown = [s for s in cfg.signals if s not in pair.default_bounds]
            if unknown:
                raise ConfigError(f"error_gain.signals {unknown} are not inputs {list(pair.default_bounds)}")
            signals = {s: pair.default_bounds[s] for s in cfg.signals}
        return ErrorGain(pair=pair, n_segments=cfg.n_segments, segment_steps=cfg.segment_steps,
                         signals=signals, noise_seed=cfg.seed)

    def closed_loop(self, lft: LFT) -> LFT:
        """Open loop: the model's LFT itself, from u (= d) to y."""
        return lft


def make_case(config: StudyConfig, small: SmallSystem | None = None) -> Case:
    """The case of ``config.system.name`` (or of a given SmallSystem, for tests and own systems)."""
    if small is not None:
        return SmallCase(config, small)
    if config.system.name == "uas":
        return UASCase(config)
    return SmallCase(config)
