"""The benchmark's falsification problems, and env specs for the command-line tools.

Problems (:func:`problem`):

- ``lti-P``: an LTI pair with an exact answer (:func:`lftgym.envs.exact_gain`), P searched
  parameters (two disturbance channels, P / 2 segments of 10 samples, P even): a lightly damped
  three-mode reference against a two-mode model with shifted frequencies and damping; its
  seeding model (:func:`lti_seed_model`) is the same error map with 3 % modal errors;
- ``pendulum``, ``duffing``: a small nonlinear system against its linearisation (``ErrorGain``
  with ``pair="small"``);
- ``uas``: the UAS ErrorGain problem of issue 13: the nonlinear closed loop against the loop the
  IQC analysis sees (``kind="iqc"``), the normalised d (18 channels) searched over 60 s (12
  segments of 250 samples), the envelope as a constraint; ``uas-gain``: the nonlinear loop's own
  d -> x_bar gain (the sandwich's lower bound); both seeded by the linear closed loop;
- ``coverage``: the ``Coverage`` env.

:func:`make_env` also accepts a registered Gymnasium id (``lftgym/ErrorGain-v0``) or a
``module:callable`` factory, with keyword arguments.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module

import numpy as np

from lftgym.errors import ConfigError

PROBLEMS = ("lti-8", "lti-20", "lti-40", "pendulum", "duffing", "uas", "uas-gain", "coverage")


@dataclass(frozen=True)
class Problem:
    """A named falsification problem: how to build its env and whether an exact answer exists."""

    name: str
    make: Callable[[], object]
    exact: bool
    description: str
    #: a known linear model of the env's map d -> delta y for model seeding (agents.seeding)
    seed_model: Callable[[], object] | None = None

    def exact_gain(self, env) -> float | None:
        """The exact supremum of the objective where one is known, else None."""
        if not self.exact:
            return None
        from lftgym.envs import exact_gain

        return exact_gain(env)[0]


def _modes(freqs, damping, rng, n_in: int, n_out: int, dt: float):
    """A discrete (A, B, C, D) with second-order modes ``s^2 + 2 z w s + w^2`` (ZOH at ``dt``),
    B and C standard normal from ``rng``."""
    from lftgym.envs.family import modal_system

    n = 2 * len(freqs)
    B = rng.standard_normal((n, n_in))
    C = rng.standard_normal((n_out, n))
    return modal_system(freqs, damping, B, C, dt)


def lti_pair(seed: int = 0, *, dt: float = 0.1):
    """The benchmark's LTI pair ``(reference, model)``: 3 modes against 2 perturbed modes.

    The same ``seed`` gives the same B and C for both, so the model is a reduced, detuned copy.
    """
    freqs, damping = np.array([0.8, 1.9, 3.5]), np.array([0.08, 0.15, 0.25])
    reference = _modes(freqs, damping, np.random.default_rng(seed), 2, 2, dt)
    model_full = _modes(freqs * 1.08, damping * 1.5, np.random.default_rng(seed), 2, 2, dt)
    A, B, C, D = model_full
    model = (A[:4, :4], B[:4], C[:, :4], D)  # drop the fastest mode
    return reference, model


def lti_seed_model(seed: int = 0, *, dt: float = 0.1, error: float = 0.03):
    """A known but imperfect linear model of the LTI benchmark's error map d -> delta y.

    The error system of :func:`lti_pair` rebuilt with every modal frequency and damping of the
    reference and model off by the relative ``error`` (as an identified model would be); a
    discrete StateSpace for model seeding (:mod:`agents.seeding`).
    """
    from lftgym.envs.pairs import LTIPair

    freqs, damping = np.array([0.8, 1.9, 3.5]) * (1 + error), np.array([0.08, 0.15, 0.25]) * (1 - error)
    reference = _modes(freqs, damping, np.random.default_rng(seed), 2, 2, dt)
    A, B, C, D = _modes(freqs * 1.08, damping * 1.5, np.random.default_rng(seed), 2, 2, dt)
    return LTIPair(reference, (A[:4, :4], B[:4], C[:, :4], D)).error_system()


def uas_seed_model():
    """The UAS loop's linear closed loop at trim, d (18, normalised) -> x_bar (12), dt 0.02: the
    LFT's nominal part. It models the ``uas-gain`` map; for the ``uas`` error pair (whose loops
    share this linearisation) its worst case is a start that drives the loops far from trim."""
    from lftgym.systems.uas.closed_loop import ClosedLoop

    return ClosedLoop().linear_closed_loop()


def _lti(params: int):
    if params < 2 or params % 2:
        raise ConfigError(f"lti-P needs an even number of parameters P >= 2, got {params}")

    def make():
        from lftgym.envs import lti_error_gain

        reference, model = lti_pair()
        return lti_error_gain(reference, model, n_segments=params // 2, segment_steps=10)

    return Problem(f"lti-{params}", make, True,
                   f"LTI pair (3 vs 2 modes), 2 channels x {params // 2} segments, exact answer",
                   lti_seed_model)


def problem(name: str) -> Problem:
    """The benchmark problem ``name`` (see :data:`PROBLEMS`; ``lti-P`` for any even P)."""
    m = re.fullmatch(r"lti-(\d+)", name)
    if m:
        return _lti(int(m.group(1)))
    if name in ("pendulum", "duffing"):
        def make():
            from lftgym.envs import ErrorGain

            return ErrorGain(pair="small", system=name, n_segments=10, segment_steps=10)

        return Problem(name, make, False, f"{name} against its linearisation, 10 segments")
    if name in ("uas", "uas-gain"):
        kind = "iqc" if name == "uas" else "gain"

        def make():
            from lftgym.envs import ErrorGain

            return ErrorGain(pair="uas", kind=kind, n_segments=12, segment_steps=250)

        what = ("UAS closed loop against the loop the IQC sees (normalised d, 18 channels, 60 s, "
                "envelope as a constraint)" if kind == "iqc" else
                "UAS closed loop's own gain d -> x_bar (normalised d, 60 s, envelope as a constraint)")
        return Problem(name, make, False, what, uas_seed_model)
    if name == "coverage":
        def make():
            from lftgym.envs import Coverage

            return Coverage()

        return Problem(name, make, False, "Coverage of the envelope by trajectories")
    raise ConfigError(f"unknown problem {name!r}; known: {', '.join(PROBLEMS)} (lti-P for any even P)")


def make_env(spec: str, **kwargs):
    """An env from a problem name, a registered Gymnasium id or a ``module:callable`` factory.

    Raises
    ------
    ConfigError
        For an unknown spec, or keyword arguments that the env refuses (whatever it raised,
        in one line).
    """
    import gymnasium as gym

    try:
        return _make_env(spec, kwargs)
    except ConfigError:
        raise
    except (gym.error.Error, TypeError, ValueError, AttributeError, KeyError) as exc:
        shown = f" with {kwargs}" if kwargs else ""
        text = (str(exc).strip().splitlines() or [""])[0]
        raise ConfigError(f"env {spec!r}{shown} cannot be made ({type(exc).__name__}: {text})"
                          ) from exc


def _make_env(spec: str, kwargs: dict):
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"an env spec must be a non-empty string, got {spec!r}")
    if ":" in spec and "/" not in spec:
        module, _, attr = spec.partition(":")
        try:
            factory = getattr(import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"cannot import the env factory {spec!r}: {exc}") from exc
        return factory(**kwargs)
    if "/" in spec or re.fullmatch(r".+-v\d+", spec):
        import gymnasium as gym

        import lftgym.envs  # noqa: F401  (registers the lftgym ids)

        return gym.make(spec, **kwargs)
    if kwargs:
        raise ConfigError(f"problem {spec!r} takes no keyword arguments; use a Gymnasium id instead")
    return problem(spec).make()
