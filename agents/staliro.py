"""S-TaLiRo-style falsification: minimise the robustness of a specification over the parameters.

The robustness of each simulation is computed from its final ``info`` by a
:class:`~agents.stl.Specification`; negative robustness means the simulation falsified it. Two
minimisers, as in S-TaLiRo (Annpureddy et al., TACAS 2011):

- ``staliro-sa``: simulated annealing with hit-and-run proposals (S-TaLiRo's default);
- ``staliro-ce``: the cross-entropy method with a diagonal Gaussian (truncated to the box by clipping).

Both record the env's objective like every agent, plus ``info["robustness"]`` per simulation, and
``extras``: ``best_robustness``, ``falsified`` and ``falsified_at`` (0-based index of the first
falsifying simulation, or None).
"""

from __future__ import annotations

import numpy as np

from agents._checks import check_bool, check_float, check_int
from agents.base import Agent, CountingEvaluator
from agents.stl import Atom, Specification, as_specification
from lftgym.errors import ConfigError


class _StaliroAgent(Agent):
    """Shared part: the specification, robustness bookkeeping and the stopping rule."""

    def __init__(self, *, spec: str | Specification | None = None, threshold: float | None = None,
                 stop_on_falsification: bool = True) -> None:
        if spec is None and threshold is None:
            raise ConfigError("give a specification (spec='always[0,inf](y < 2)') or a threshold "
                              "for the property 'objective < threshold'")
        if spec is not None and threshold is not None:
            raise ConfigError("give either spec or threshold, not both")
        if spec is not None and not isinstance(spec, (str, Specification)):
            raise ConfigError(f"spec must be an STL formula (a string) or a Specification, got "
                              f"{spec!r}")
        if threshold is not None:
            threshold = check_float(threshold, "threshold")
        self.spec = str(spec) if spec is not None else f"objective < {threshold!r}"
        self.threshold = threshold
        self.stop_on_falsification = check_bool(stop_on_falsification, "stop_on_falsification")
        self._spec = (as_specification(spec) if spec is not None
                      else Atom("objective", "<", float(threshold)))

    def _robustness(self, evaluator: CountingEvaluator, params: np.ndarray) -> np.ndarray:
        """Simulate a batch and return its robustness values (also stored in each info)."""
        _, infos = evaluator.evaluate(params, with_info=True)
        rob = np.array([self._spec.robustness(info) for info in infos])
        for e, r in zip(evaluator.result.evaluations[-len(rob):], rob):
            e.info["robustness"] = float(r)
        return rob

    def _done(self, evaluator: CountingEvaluator) -> bool:
        if evaluator.remaining <= 0:
            return True
        return self.stop_on_falsification and self._first_falsified(evaluator) is not None

    @staticmethod
    def _first_falsified(evaluator: CountingEvaluator) -> int | None:
        for i, e in enumerate(evaluator.result.evaluations):
            if e.info.get("robustness", np.inf) < 0:
                return i
        return None

    def _finish(self, evaluator: CountingEvaluator) -> None:
        rob = [e.info["robustness"] for e in evaluator.result.evaluations]
        first = self._first_falsified(evaluator)
        best = int(np.argmin(rob))
        evaluator.result.extras.update(
            spec=self.spec, best_robustness=float(rob[best]), best_robustness_index=best,
            best_robustness_params=evaluator.result.evaluations[best].params,
            falsified=first is not None, falsified_at=first)


def hit_and_run(x: np.ndarray, n: int, step: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` hit-and-run proposals from ``x`` inside the box ``[-1, 1]^dim``.

    Each moves ``x`` along a uniformly random direction ``d`` by ``t ~ U[step lo, step hi]``, where
    ``[lo, hi]`` is the chord of the box through ``x`` along ``d`` (Smith 1984).
    """
    d = rng.standard_normal((n, x.size))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-1.0 - x) / d, (1.0 - x) / d
    lo = np.where(d != 0, np.minimum(t1, t2), -np.inf).max(axis=1)
    hi = np.where(d != 0, np.maximum(t1, t2), np.inf).min(axis=1)
    t = rng.uniform(step * lo, step * hi)
    return np.clip(x + t[:, None] * d, -1.0, 1.0)


class SimulatedAnnealing(_StaliroAgent):
    """Simulated annealing with hit-and-run proposals over ``[-1, 1]^param_dim``.

    A proposal moves the current point along a uniformly random direction by a uniform step within
    ``step`` times the chord of the box along that direction (hit-and-run). It is accepted by the
    Metropolis rule ``exp(-(rho_new - rho) / T)``; the temperature starts at ``t0`` times the
    robustness scale of the first point and is multiplied by ``cooling`` each iteration; ``step``
    adapts towards the acceptance rate ``target_acceptance``.

    Parameters
    ----------
    spec, threshold : see :class:`_StaliroAgent` (one of them)
    stop_on_falsification : bool
        Stop at the first negative robustness (S-TaLiRo's default).
    batch_size : int
        Proposals per iteration, simulated as one batch; the best is put to the Metropolis test.
    t0, cooling, step, target_acceptance : float
        Annealing schedule and proposal settings.
    """

    name = "staliro-sa"

    def __init__(self, *, spec=None, threshold=None, stop_on_falsification: bool = True,
                 batch_size: int = 1, t0: float = 0.1, cooling: float = 0.98, step: float = 0.5,
                 target_acceptance: float = 0.4) -> None:
        super().__init__(spec=spec, threshold=threshold, stop_on_falsification=stop_on_falsification)
        self.batch_size = check_int(batch_size, "batch_size", 1)
        self.t0 = check_float(t0, "t0", 0.0, open_low=True)
        self.cooling = check_float(cooling, "cooling", 0.0, 1.0, open_low=True)
        self.step = check_float(step, "step", 0.0, 1.0, open_low=True)
        self.target_acceptance = check_float(target_acceptance, "target_acceptance", 0.0, 1.0,
                                             open_low=True, open_high=True)

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        rng = np.random.default_rng(seed)
        dim = evaluator.param_dim
        x = rng.uniform(-1.0, 1.0, dim)
        rho = float(self._robustness(evaluator, x[None])[0])
        temp = self.t0 * max(abs(rho), 1e-12) if np.isfinite(rho) else self.t0
        step = self.step
        while not self._done(evaluator):
            n = min(self.batch_size, evaluator.remaining)
            cand = hit_and_run(x, n, step, rng)
            rob = self._robustness(evaluator, cand)
            j = int(np.argmin(rob))
            delta = rob[j] - rho
            accept = delta <= 0 or rng.random() < np.exp(-delta / temp)
            if accept:
                x, rho = cand[j], float(rob[j])
            # multiplicative step control, stationary at the target acceptance rate
            p = self.target_acceptance
            step = float(np.clip(step * 1.1 ** (1.0 if accept else -p / (1 - p)), 1e-4, 1.0))
            temp *= self.cooling
        self._finish(evaluator)


class CrossEntropy(_StaliroAgent):
    """The cross-entropy method: a diagonal Gaussian refitted to the elite samples each round.

    Parameters
    ----------
    spec, threshold, stop_on_falsification : see :class:`SimulatedAnnealing`
    population : int
        Samples per round, simulated as one batch.
    elite_fraction : float
        Fraction of lowest-robustness samples the distribution is refitted to.
    smoothing : float
        Weight of the new estimate in the update ``theta <- a theta_new + (1 - a) theta``.
    sigma0 : float
        Initial standard deviation (mean at the box centre).
    """

    name = "staliro-ce"

    def __init__(self, *, spec=None, threshold=None, stop_on_falsification: bool = True,
                 population: int = 40, elite_fraction: float = 0.2, smoothing: float = 0.7,
                 sigma0: float = 0.7) -> None:
        super().__init__(spec=spec, threshold=threshold, stop_on_falsification=stop_on_falsification)
        self.population = check_int(population, "population", 2)
        self.elite_fraction = check_float(elite_fraction, "elite_fraction", 0.0, 1.0, open_low=True,
                                          open_high=True)
        self.smoothing = check_float(smoothing, "smoothing", 0.0, 1.0, open_low=True)
        self.sigma0 = check_float(sigma0, "sigma0", 0.0, open_low=True)

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        rng = np.random.default_rng(seed)
        dim = evaluator.param_dim
        mean, std = np.zeros(dim), np.full(dim, self.sigma0)
        a = self.smoothing
        while not self._done(evaluator):
            n = min(self.population, evaluator.remaining)
            x = np.clip(mean + std * rng.standard_normal((n, dim)), -1.0, 1.0)
            rob = self._robustness(evaluator, x)
            n_elite = max(1, int(round(self.elite_fraction * n)))
            elite = x[np.argsort(rob, kind="stable")[:n_elite]]
            mean = a * elite.mean(axis=0) + (1 - a) * mean
            std = a * elite.std(axis=0) + (1 - a) * std
        self._finish(evaluator)
