"""Families of falsification problems: distributions over error pairs that one policy can serve.

A :class:`Family` draws members (error pairs with the same numbers of searched signals and error
outputs) from a generator and builds each member's ErrorGain env with the family's segmentation.
The envs a policy is trained on, one member per episode, are in :mod:`lftgym.envs.family_env`.

Families (:func:`make_family`, specs ``name`` or ``name:key=value,...``):

- ``lti``: random stable LTI pairs of given sizes, each with its exact answer
  (:func:`lftgym.envs.exact_gain`): a reference of ``modes`` lightly damped second-order modes
  (frequencies log-uniform in ``frequencies`` rad/s, damping ratios uniform in ``damping``, input
  and output matrices standard normal) against a model of its first ``model_modes`` modes with
  each frequency detuned by up to ``detuning`` and each damping ratio off by up to
  ``damping_error`` (relative), as an identified model would be;
- ``small``: the small nonlinear systems (:mod:`lftgym.systems.small`: ``pendulum``, ``duffing``,
  ``saturated``) with each parameter drawn within ``spread`` (relative) of its default, against
  their linearisation; the members of the kinds in ``black_box`` (``saturated``: a kink has no
  derivative) hide their adjoint (:class:`BlackBoxPair`); ``saturated`` is ``small`` with the
  saturated system alone;
- ``uas``: the UAS error pairs (:class:`~lftgym.envs.uas_pair.UASPair`) over pair kind, airspeed
  and turbulence, and over m where reduced models are given (m = 0: the linear model).

Streams: training draws members from generators seeded by single integers (``reset(seed=s)``);
:meth:`Family.member` draws the held-out, validation and hidden members from generators seeded by
``(stream key, index)`` pairs, which no single-integer seed reproduces.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.linalg import block_diag

from lftgym._checks import check_choice, check_integer, check_number
from lftgym.envs.error_gain import ErrorGain
from lftgym.envs.pairs import ErrorPair, SmallSystemPair
from lftgym.envs.specs import parse_spec
from lftgym.errors import ConfigError
from lftgym.statespace import zoh
from lftgym.systems import small

__all__ = ["BlackBoxPair", "Family", "LTIFamily", "Member", "SmallFamily", "UASFamily",
           "FAMILIES", "STREAMS", "make_family", "modal_system"]

#: the entropy keys of the member streams that training never draws from
STREAMS = {"held-out": 0x4E1D, "validation": 0x7A11, "hidden": 0x5EC2}
_SMALL_MAKERS = {"pendulum": small.pendulum, "duffing": small.duffing, "saturated": small.saturated}


def modal_system(freqs, damping, B: np.ndarray, C: np.ndarray, dt: float):
    """Discrete ``(A, B, C, D)`` of second-order modes ``s^2 + 2 z w s + w^2`` (ZOH at ``dt``);
    ``B`` (2 modes, inputs) and ``C`` (outputs, 2 modes) act on the modes' (position, rate)."""
    A = block_diag(*(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]) for w, z in zip(freqs, damping)))
    Ad, Bd = zoh(A, B, dt)
    return Ad, Bd, np.asarray(C, dtype=float), np.zeros((C.shape[0], B.shape[1]))


@dataclass(frozen=True)
class Member:
    """One member of a family: its pair, its kind and the parameters it was drawn with."""

    pair: ErrorPair
    kind: str
    parameters: dict[str, Any] = field(default_factory=dict)


class BlackBoxPair(ErrorPair):
    """A pair simulated as ``pair`` is, without its adjoint (gradient-based agents refuse it)."""

    def __init__(self, pair: ErrorPair) -> None:
        self.inner = pair
        for name in ("signal_names", "default_bounds", "obs_dim", "dt", "initial_values",
                     "constant_signals", "default_interpolation"):
            setattr(self, name, getattr(pair, name))

    def draw_noise(self, rng, horizon):
        return self.inner.draw_noise(rng, horizon)

    def initial(self, batch):
        return self.inner.initial(batch)

    def advance(self, state, signals, start, noise):
        return self.inner.advance(state, signals, start, noise)

    def observe(self, state):
        return self.inner.observe(state)


class Family(ABC):
    """A distribution over error pairs sharing their numbers of signals and outputs.

    Parameters
    ----------
    n_segments, segment_steps : int
        The segmentation of every member's env.
    """

    name: str = "family"
    #: whether every member has an exact answer (:func:`lftgym.envs.exact_gain`)
    exact: bool = False

    def __init__(self, *, n_segments: int, segment_steps: int) -> None:
        self.n_segments = check_integer(n_segments, "n_segments", low=1)
        self.segment_steps = check_integer(segment_steps, "segment_steps", low=1)

    @abstractmethod
    def draw(self, rng: np.random.Generator) -> Member:
        """A random member."""

    def settings(self) -> dict[str, Any]:
        """The keyword settings that rebuild the family (``make_family(name, **settings)``)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self).items()
                if not k.startswith("_")}

    def spec(self) -> str:
        """The family as a :func:`make_family` spec string."""
        items = ",".join(f"{k}={v!r}".replace(" ", "") for k, v in self.settings().items())
        return f"{self.name}:{items}"

    def env(self, member: Member) -> ErrorGain:
        """The member's ErrorGain env (the family's segmentation, the pair's default signals)."""
        return ErrorGain(pair=member.pair, n_segments=self.n_segments, segment_steps=self.segment_steps)

    def member(self, stream: str, index: int) -> Member:
        """Member ``index`` of a stream that training never draws from (module docstring)."""
        check_choice(stream, "stream", tuple(STREAMS))
        return self.draw(np.random.default_rng([STREAMS[stream], check_integer(index, "index", low=0)]))

    def reference(self, env) -> float | None:
        """The exact answer of a member's env where the family has one, else None."""
        if not self.exact:
            return None
        from lftgym.envs.exact import exact_gain

        return exact_gain(env)[0]


def _range(value, name: str, *, low: float = 0.0) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ConfigError(f"{name} must be a (low, high) pair, got {value!r}")
    lo, hi = (check_number(v, f"{name}[{i}]", low=low) for i, v in enumerate(value))
    if lo > hi:
        raise ConfigError(f"{name} = {value!r}: low exceeds high; pass (low, high)")
    return lo, hi


class LTIFamily(Family):
    """Random stable LTI pairs of given sizes with exact answers (module docstring).

    Parameters
    ----------
    modes, model_modes : int
        Second-order modes of the reference and of the model (``model_modes <= modes``).
    inputs, outputs : int
        Disturbance channels and outputs.
    dt : float
        Sample time (s) of the ZOH discretisation.
    frequencies, damping : (low, high)
        Ranges of the modal frequencies (rad/s, drawn log-uniformly) and damping ratios.
    detuning, damping_error : float
        The model's largest relative error in each frequency and damping ratio.
    n_segments, segment_steps : int
        Segmentation (each segment holds one value per channel in [-1, 1]).
    """

    name, exact = "lti", True

    def __init__(self, *, modes: int = 3, model_modes: int = 2, inputs: int = 2, outputs: int = 2,
                 dt: float = 0.1, frequencies=(0.5, 4.0), damping=(0.05, 0.3), detuning: float = 0.1,
                 damping_error: float = 0.5, n_segments: int = 10, segment_steps: int = 10) -> None:
        super().__init__(n_segments=n_segments, segment_steps=segment_steps)
        self.modes = check_integer(modes, "modes", low=1)
        self.model_modes = check_integer(model_modes, "model_modes", low=0, high=self.modes)
        self.inputs = check_integer(inputs, "inputs", low=1)
        self.outputs = check_integer(outputs, "outputs", low=1)
        self.dt = check_number(dt, "dt", low=0.0, open_low=True)
        self.frequencies = _range(frequencies, "frequencies")
        self.damping = _range(damping, "damping")
        if self.frequencies[0] <= 0 or self.damping[0] <= 0:
            raise ConfigError("frequencies and damping must be positive (stable, lightly damped modes)")
        self.detuning = check_number(detuning, "detuning", low=0.0, high=0.9)
        self.damping_error = check_number(damping_error, "damping_error", low=0.0, high=0.9)

    def systems(self, rng: np.random.Generator) -> tuple[tuple, tuple, dict[str, Any]]:
        """A random ``(reference, model, parameters)``: two ``(A, B, C, D)`` tuples and what was drawn."""
        n, m = self.modes, self.model_modes
        freqs = np.exp(rng.uniform(*np.log(self.frequencies), n))
        zeta = rng.uniform(*self.damping, n)
        B = rng.standard_normal((2 * n, self.inputs))
        C = rng.standard_normal((self.outputs, 2 * n))
        model_freqs = freqs[:m] * (1.0 + rng.uniform(-self.detuning, self.detuning, m))
        model_zeta = zeta[:m] * (1.0 + rng.uniform(-self.damping_error, self.damping_error, m))
        reference = modal_system(freqs, zeta, B, C, self.dt)
        if m:
            model = modal_system(model_freqs, model_zeta, B[:2 * m], C[:, :2 * m], self.dt)
        else:                                     # the zero model: the reference's own gain
            model = (np.zeros((1, 1)), np.zeros((1, self.inputs)), np.zeros((self.outputs, 1)),
                     np.zeros((self.outputs, self.inputs)))
        return reference, model, {"frequencies": freqs.tolist(), "damping": zeta.tolist(),
                                  "model_frequencies": model_freqs.tolist(),
                                  "model_damping": model_zeta.tolist()}

    def draw(self, rng):
        from lftgym.envs.pairs import LTIPair

        reference, model, parameters = self.systems(rng)
        return Member(LTIPair(reference, model), "lti", parameters)


class SmallFamily(Family):
    """Small nonlinear systems with random parameters against their linearisation.

    Parameters
    ----------
    systems : sequence of str
        Kinds drawn uniformly: ``pendulum``, ``duffing``, ``saturated``
        (:mod:`lftgym.systems.small`; all have one input and two states, compared as outputs).
    spread : float
        Each keyword parameter of the system's maker is its default times ``U(1 - spread,
        1 + spread)``.
    black_box : sequence of str
        Kinds whose members hide their adjoint (:class:`BlackBoxPair`).
    dt : float
        Sample time of the pair.
    n_segments, segment_steps : int
        Segmentation.
    """

    name = "small"

    def __init__(self, *, systems=("pendulum", "duffing", "saturated"), spread: float = 0.3,
                 black_box=("saturated",), dt: float = 0.05, n_segments: int = 10,
                 segment_steps: int = 10) -> None:
        super().__init__(n_segments=n_segments, segment_steps=segment_steps)
        if isinstance(systems, str) or not systems:
            raise ConfigError(f"systems must be a non-empty list of {sorted(_SMALL_MAKERS)}, got {systems!r}")
        self.systems = tuple(check_choice(s, "systems", tuple(_SMALL_MAKERS)) for s in systems)
        self.black_box = tuple(check_choice(s, "black_box", tuple(_SMALL_MAKERS)) for s in black_box)
        self.spread = check_number(spread, "spread", low=0.0, high=0.9)
        self.dt = check_number(dt, "dt", low=0.0, open_low=True)

    def draw(self, rng):
        kind = self.systems[int(rng.integers(len(self.systems)))]
        maker = _SMALL_MAKERS[kind]
        defaults = {p.name: p.default for p in inspect.signature(maker).parameters.values()}
        params = {k: float(v * rng.uniform(1.0 - self.spread, 1.0 + self.spread))
                  for k, v in defaults.items()}
        pair = SmallSystemPair(maker(**params), dt=self.dt)
        return Member(BlackBoxPair(pair) if kind in self.black_box else pair, kind, params)


class UASFamily(Family):
    """The UAS error pairs over pair kind, airspeed, turbulence and (given models) m.

    Parameters
    ----------
    kinds : sequence of str
        UAS pair kinds (``iqc``, ``eom``).
    airspeeds : sequence of float
        Trim airspeeds (m/s) drawn from (each member's loops are built once and kept).
    turbulence : sequence of str
        Turbulence settings drawn from (``light``, ``moderate``, ``none``).
    models : dict of int to PolyLPV, optional
        Reduced EOM models by m (from the study); m = 0, the linear model, is always a member.
    n_segments, segment_steps : int
        Segmentation (default 12 segments of 5 s at dt = 0.02 s, the study's horizon).
    """

    name = "uas"

    def __init__(self, *, kinds=("iqc", "eom"), airspeeds=(23.0, 25.0, 27.0),
                 turbulence=("light", "moderate"), models: dict | None = None,
                 n_segments: int = 12, segment_steps: int = 250) -> None:
        from lftgym.envs.uas_pair import PAIR_KINDS

        super().__init__(n_segments=n_segments, segment_steps=segment_steps)
        self.kinds = tuple(check_choice(k, "kinds", PAIR_KINDS[:2]) for k in kinds)
        self.airspeeds = tuple(check_number(a, "airspeeds", low=15.0, high=35.0) for a in airspeeds)
        self.turbulence = tuple(check_choice(t, "turbulence", ("light", "moderate", "none"))
                                for t in turbulence)
        self._models = {0: "linear", **dict(models or {})}
        self.ms = sorted(self._models)
        if not (self.kinds and self.airspeeds and self.turbulence):
            raise ConfigError("kinds, airspeeds and turbulence must each name at least one setting")
        self._pair = lru_cache(maxsize=None)(self._build)

    def _build(self, kind: str, airspeed: float, turbulence: str, m: int) -> ErrorPair:
        from lftgym.envs.uas_pair import UASPair

        return UASPair(kind=kind, airspeed=airspeed, turbulence=turbulence, model=self._models[m])

    def draw(self, rng):
        choice = {"kind": self.kinds[int(rng.integers(len(self.kinds)))],
                  "airspeed": self.airspeeds[int(rng.integers(len(self.airspeeds)))],
                  "turbulence": self.turbulence[int(rng.integers(len(self.turbulence)))],
                  "m": self.ms[int(rng.integers(len(self.ms)))]}
        return Member(self._pair(**choice), f"uas-{choice['kind']}", choice)

    def settings(self):
        out = super().settings()
        out.pop("ms")
        return out


FAMILIES = {"lti": LTIFamily, "small": SmallFamily, "uas": UASFamily}


def make_family(spec: str | Family, **settings) -> Family:
    """A family from its name (``lti``, ``small``, ``saturated``, ``uas``) and keyword settings,
    or from a spec string ``name:key=value,...`` (values as Python literals).

    Raises
    ------
    ConfigError
        For an unknown family or setting, or a setting the family refuses.
    """
    if isinstance(spec, Family):
        return spec
    name, parsed = parse_spec(spec, "family")
    settings = {**parsed, **settings}
    if name == "saturated":
        name, settings = "small", {"systems": ("saturated",), **settings}
    if name not in FAMILIES:
        raise ConfigError(f"unknown family {name!r}; use one of {sorted([*FAMILIES, 'saturated'])}")
    cls = FAMILIES[name]
    known = [p for p in inspect.signature(cls).parameters]
    unknown = sorted(set(settings) - set(known))
    if unknown:
        raise ConfigError(f"family {name!r} has no setting {', '.join(map(repr, unknown))}; its "
                          f"settings are {', '.join(known)}")
    return cls(**settings)

