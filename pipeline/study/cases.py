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
from typing import Any

import numpy as np

from lftgym.envelope import Envelope
from lftgym.envs import ErrorGain
from lftgym.envs.pairs import SmallSystemPair
from lftgym.errors import ConfigError
from lftgym.integrate import rk4_step
from lftgym.lft import LFT
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.system import NonlinearSystem
from lftgym.systems.small import SmallSystem
from pipeline.coverage_data import CoverageData, uniform_spread
from pipeline.interconnect import feedback
from pipeline.study.config import CoverageConfig, EnvelopeConfig, ErrorGainConfig, StudyConfig

#: ``model`` of an error environment: "linear" (m = 0) or a PolyLPV with its scheduling map
Model = str | tuple[PolyLPV, Callable[[np.ndarray, np.ndarray], np.ndarray] | None]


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


def segmentation(cfg: ErrorGainConfig, dt: float, default: tuple[int, int]) -> dict[str, int]:
    """``n_segments`` and ``segment_steps`` of an error env from ``cfg``'s horizon and segment
    lengths (s), each defaulting to ``default = (n_segments, segment_steps)``."""
    n_default, steps_default = default
    segment = cfg.segment_s if cfg.segment_s is not None else steps_default * dt
    horizon = cfg.horizon_s if cfg.horizon_s is not None else n_default * steps_default * dt
    steps = max(1, int(round(segment / dt)))
    n = int(round(horizon / (steps * dt)))
    if n < 1:
        raise ConfigError(f"error_gain.horizon_s ({horizon:g} s) is shorter than one segment ({steps * dt:g} s)")
    return {"n_segments": n, "segment_steps": steps}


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

    #: the error pairs this case can build (``error_gain.pairs`` picks among them)
    pair_kinds: tuple[str, ...] = ("iqc",)

    @abstractmethod
    def error_env(self, model: Model, cfg: ErrorGainConfig, *, kind: str = "iqc",
                  scheduling_bounds=None) -> ErrorGain:
        """ErrorGain env of the system against ``model`` (eq. (14)); ``kind`` picks the pair and
        ``scheduling_bounds`` (lower, upper) end a run whose model scheduling leaves them."""

    def gain_env(self, cfg: ErrorGainConfig) -> ErrorGain:
        """Falsification env of the nonlinear system's own gain ``||y|| / ||d||``."""
        zero = zero_model(self.system.n, self.system.nu, self.performance_outputs)
        return self.error_env((zero, None), cfg)

    def disturbance(self) -> dict[str, Any] | None:
        """The disturbance's channels, units and gains per group (None: d is the input, unscaled)."""
        return None

    def search_channels(self) -> tuple[str, ...]:
        """The channels of d an error search can search (``error_gain.signals`` names them)."""
        return tuple(self.system.input_names)

    def seed_model(self):
        """A linear model of the falsified maps (d -> performance output) for model seeding: the
        discrete linearisation at the operating point."""
        return linearize(self.system, self.x0, self.u0).discretize(self.dt)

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
        self.pair_kinds = ("iqc", "eom")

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
        """Falsification of the spread with the Coverage env and ``cfg.agent``; the best runs replayed.

        The agent maximises the spread V over the env's manoeuvre (initial deviation, steady wind,
        FPA and turn-rate histories, ``lftgym.envs.coverage``); the ``cfg.database`` runs with the
        largest spreads (all runs if None) are replayed for their in-envelope samples, their
        reference headings and simulation steps, and with ``cfg.mirror`` their lateral mirror
        images are flown too. The samples are the state relative to the path
        (:func:`lftgym.systems.uas.reference.relative_state`): the heading relative to the
        reference's, which is what H bounds and the models are scheduled on.
        """
        import agents
        from lftgym.envs import Coverage
        from lftgym.envs.uas_pair import uas_absolute, uas_envelope_columns
        env = Coverage(n_segments=cfg.n_segments, segment_steps=cfg.segment_steps, airspeed=self.airspeed,
                       dt=self.dt, turbulence=self.turbulence, envelope=self.envelope,
                       initial_fraction=cfg.initial_fraction, noise_seed=cfg.seed)
        result = agents.make(cfg.agent).run(env, cfg.budget, seed=cfg.seed)
        order = np.argsort(-result.objectives, kind="stable")[:cfg.database]       # None: all of them
        params = np.array([result.evaluations[i].params for i in order])
        spreads, infos = env.evaluate(params, return_info=True)
        if cfg.mirror:
            mirrored = Coverage(n_segments=cfg.n_segments, segment_steps=cfg.segment_steps,
                                airspeed=self.airspeed, dt=self.dt, turbulence=self.turbulence,
                                envelope=self.envelope, initial_fraction=cfg.initial_fraction, mirror=True,
                                noise_seed=cfg.seed)
            more, more_infos = mirrored.evaluate(params, return_info=True)
            spreads, infos = np.r_[spreads, more], infos + more_infos
        cols = uas_envelope_columns(self.envelope)
        runs, steps, unit, headings = [], [], [], []
        for info in infos:
            samples = info.get("samples") or {"x_bar": np.zeros((0, 12)), "u_bar": np.zeros((0, 6)),
                                              "psi_ref": np.zeros(0), "step": np.zeros(0, int)}
            x_bar, u_bar = samples["x_bar"], samples["u_bar"]          # x_bar relative to the path
            runs.append(np.concatenate([x_bar, u_bar], axis=1))
            steps.append(np.asarray(samples["step"], dtype=int))
            headings.append(np.asarray(samples["psi_ref"], dtype=float))
            unit.append(self.envelope.normalise(uas_absolute(self.loop, x_bar, u_bar, cols)))
        v_h = uniform_spread(*env.deviation_bounds(), env.horizon)
        return CoverageData(runs, steps, unit, np.asarray(spreads, float), v_h, result.curve,
                            result.n_simulations + len(infos),
                            f"{cfg.agent} on Coverage-v0" + (" with lateral mirror images" if cfg.mirror else ""),
                            {"best_spread": result.best_objective}, headings)

    def _env(self, pair, cfg: ErrorGainConfig) -> ErrorGain:
        """The env on ``pair`` searching ``cfg.signals`` (default: every channel of d) in the
        pair's default box (:meth:`lftgym.envs.uas_pair.UASPair.box`)."""
        names = list(pair.signal_names)
        chosen = list(pair.live_channels) if cfg.signals is None else list(cfg.signals)
        unknown = [n for n in chosen if n not in names]
        if unknown:
            raise ConfigError(f"error_gain.signals {unknown} are not channels of the UAS disturbance {names}")
        return ErrorGain(pair=pair, signals=pair.box(chosen), noise_seed=cfg.seed,
                         **segmentation(cfg, self.dt, pair.default_segmentation))

    def search_channels(self) -> tuple[str, ...]:
        """The 18 channels of the normalised disturbance d."""
        return tuple(self.loop.disturbance_names)

    def seed_model(self):
        """The linear closed loop at trim, d (normalised) -> x_bar: the LFT's nominal part."""
        return self.loop.linear_closed_loop()

    def disturbance(self) -> dict[str, Any]:
        """The normalised disturbance d: channels, units, the per-sample scale of the physical
        disturbance in those units, and the linear loop's H-inf norm per input group, in d's units
        and in the physical units used before (noise in the states' units, turbulence per unit
        variance of its held samples)."""
        from lftgym.control.hinf import hinf_norm
        from lftgym.statespace import StateSpace
        loop = self.loop
        cl = loop.linear_closed_loop()
        groups = {"wind": slice(0, 3), "turbulence": slice(3, 6), "sensor noise": slice(6, 18), "all": slice(0, 18)}
        physical = cl.B.copy()
        physical[:, 3:6] *= np.sqrt(np.pi / loop.dt)
        physical[:, 6:] /= loop.measurement_sigmas

        def norm(B, cols):
            return float(hinf_norm(StateSpace(cl.A, B[:, cols], cl.C, cl.D[:, cols], cl.dt))[0])

        return {"channels": list(loop.disturbance_names),
                "units": ["m/s"] * 3 + ["unit intensity"] * 3 + ["sigma"] * 12,
                "scale": [1.0] * 3 + [float(np.sqrt(np.pi / loop.dt))] * 3 + [1.0] * 12,
                "hinf_by_group": {g: norm(cl.B, c) for g, c in groups.items()},
                "hinf_by_group_physical": {g: norm(physical, c) for g, c in groups.items()}}

    def error_env(self, model: Model, cfg: ErrorGainConfig, *, kind: str = "iqc",
                  scheduling_bounds=None) -> ErrorGain:
        from lftgym.envs import UASPair
        kwargs = _model_kwargs(model)
        if scheduling_bounds is not None and kwargs.get("model") != "linear":
            kwargs["scheduling_bounds"] = scheduling_bounds
        pair = UASPair(airspeed=self.airspeed, dt=self.dt, turbulence=self.turbulence,
                       envelope=self.envelope, kind=kind, **kwargs)
        return self._env(pair, cfg)

    def gain_env(self, cfg: ErrorGainConfig) -> ErrorGain:
        """The nonlinear loop's own gain from d to x_bar (``UASPair(kind="gain")``)."""
        from lftgym.envs import UASPair
        pair = UASPair(airspeed=self.airspeed, dt=self.dt, turbulence=self.turbulence,
                       envelope=self.envelope, kind="gain")
        return self._env(pair, cfg)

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
        return CoverageData(runs, [np.flatnonzero(inside[i]) for i in range(n)], unit, spread,
                            uniform_spread(xl, xu, steps), None, n, "random piecewise-constant inputs")

    def error_env(self, model: Model, cfg: ErrorGainConfig, *, kind: str = "iqc",
                  scheduling_bounds=None) -> ErrorGain:
        """The SmallSystemPair (open loop: one pair, whatever ``kind``; no scheduling bounds)."""
        pair = SmallSystemPair(self.small, dt=self.dt, **_model_kwargs(model))
        signals = None
        if cfg.signals is not None:
            unknown = [s for s in cfg.signals if s not in pair.default_bounds]
            if unknown:
                raise ConfigError(f"error_gain.signals {unknown} are not inputs {list(pair.default_bounds)}")
            signals = {s: pair.default_bounds[s] for s in cfg.signals}
        return ErrorGain(pair=pair, signals=signals, noise_seed=cfg.seed,
                         **segmentation(cfg, self.dt, (6, 50)))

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
