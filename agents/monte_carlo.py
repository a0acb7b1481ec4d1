"""Monte Carlo falsification: uniform random and quasi-random (Halton, Sobol) parameter sampling.

This is the paper's naive falsification baseline (Section V-A): draw input signals at random in
their bounds, simulate them all, keep the worst case.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.stats import qmc

from agents._checks import check_bool, check_int
from agents.base import Agent, CountingEvaluator
from lftgym.errors import ConfigError


class MonteCarlo(Agent):
    """Uniform random search over the box ``[-1, 1]^param_dim``.

    Parameters
    ----------
    batch_size : int
        Parameter vectors simulated per call to ``evaluate`` (one vectorised simulation).
    """

    name = "monte-carlo"

    def __init__(self, *, batch_size: int = 256) -> None:
        self.batch_size = check_int(batch_size, "batch_size", 1)

    def _samples(self, dim: int, seed: int | None):
        rng = np.random.default_rng(seed)
        return lambda n: rng.uniform(-1.0, 1.0, size=(n, dim))

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        draw = self._samples(evaluator.param_dim, seed)
        while evaluator.remaining > 0:
            evaluator.evaluate(draw(min(self.batch_size, evaluator.remaining)))


class QuasiRandom(MonteCarlo):
    """Quasi-random search: a scrambled Halton or Sobol sequence mapped to ``[-1, 1]^param_dim``.

    Parameters
    ----------
    method : {"halton", "sobol"}
        The low-discrepancy sequence (``scipy.stats.qmc``).
    scramble : bool
        Randomise the sequence with the run's seed (Owen scrambling); unscrambled sequences ignore it.
    batch_size : int
        Parameter vectors simulated per call to ``evaluate``.
    """

    name = "quasi-random"
    METHODS = ("halton", "sobol")

    def __init__(self, *, method: str = "halton", scramble: bool = True, batch_size: int = 256) -> None:
        super().__init__(batch_size=batch_size)
        if method not in self.METHODS:
            raise ConfigError(f"method must be one of {self.METHODS}, got {method!r}")
        self.method = method
        self.scramble = check_bool(scramble, "scramble")

    def _samples(self, dim: int, seed: int | None):
        engine_cls = qmc.Halton if self.method == "halton" else qmc.Sobol
        engine = engine_cls(d=dim, scramble=self.scramble, seed=np.random.default_rng(seed))
        if self.method == "sobol":
            # Sobol points are balanced in blocks of powers of two; drawing any n is still valid.
            return lambda n: 2.0 * _sobol_draw(engine, n) - 1.0
        return lambda n: 2.0 * engine.random(n) - 1.0


def _sobol_draw(engine, n: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*balance properties of Sobol.*")
        return engine.random(n)
