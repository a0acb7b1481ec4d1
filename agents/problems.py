"""The benchmark's falsification problems, and env specs for the command-line tools.

Problems (:func:`problem`):

- ``lti-P``: an LTI pair with an exact answer (:func:`lftgym.envs.exact_gain`), P searched
  parameters (two disturbance channels, P / 2 segments of 10 samples, P even): a lightly damped
  three-mode reference against a two-mode model with shifted frequencies and damping;
- ``pendulum``, ``duffing``: a small nonlinear system against its linearisation (``ErrorGain``
  with ``pair="small"``);
- ``uas``: the UAS closed loop against the linearised EOM (``ErrorGain`` default);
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
from scipy.linalg import block_diag

from lftgym.errors import ConfigError
from lftgym.statespace import zoh

PROBLEMS = ("lti-8", "lti-20", "lti-40", "pendulum", "duffing", "uas", "coverage")


@dataclass(frozen=True)
class Problem:
    """A named falsification problem: how to build its env and whether an exact answer exists."""

    name: str
    make: Callable[[], object]
    exact: bool
    description: str

    def exact_gain(self, env) -> float | None:
        """The exact supremum of the objective where one is known, else None."""
        if not self.exact:
            return None
        from lftgym.envs import exact_gain

        return exact_gain(env)[0]


def _modes(freqs, damping, rng, n_in: int, n_out: int, dt: float):
    """A discrete (A, B, C, D) with second-order modes ``s^2 + 2 z w s + w^2`` (ZOH at ``dt``)."""
    A = block_diag(*(np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]]) for w, z in zip(freqs, damping)))
    n = A.shape[0]
    B = rng.standard_normal((n, n_in))
    C = rng.standard_normal((n_out, n))
    Ad, Bd = zoh(A, B, dt)
    return Ad, Bd, C, np.zeros((n_out, n_in))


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


def _lti(params: int):
    if params < 2 or params % 2:
        raise ConfigError(f"lti-P needs an even number of parameters P >= 2, got {params}")

    def make():
        from lftgym.envs import lti_error_gain

        reference, model = lti_pair()
        return lti_error_gain(reference, model, n_segments=params // 2, segment_steps=10)

    return Problem(f"lti-{params}", make, True,
                   f"LTI pair (3 vs 2 modes), 2 channels x {params // 2} segments, exact answer")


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
    if name == "uas":
        def make():
            from lftgym.envs import ErrorGain

            return ErrorGain(pair="uas")

        return Problem(name, make, False, "UAS closed loop against the linearised EOM (ErrorGain)")
    if name == "coverage":
        def make():
            from lftgym.envs import Coverage

            return Coverage()

        return Problem(name, make, False, "Coverage of the envelope by trajectories")
    raise ConfigError(f"unknown problem {name!r}; known: {', '.join(PROBLEMS)} (lti-P for any even P)")


def make_env(spec: str, **kwargs):
    """An env from a problem name, a registered Gymnasium id or a ``module:callable`` factory."""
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
