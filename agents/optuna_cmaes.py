"""Optuna's own ``CmaEsSampler``, run as Optuna runs it: the reference that ``cmaes`` is held to.

``optuna-cmaes`` runs Optuna's sampler with its defaults (one random start-up trial, the
``cmaes`` package's CMA-ES in the unit box with a sixth of it as initial step, Optuna's default
population, no restarts) on an in-memory study, one trial at a time as ``study.optimize`` does:
ask, simulate, tell. (Asking a generation at once would sample from the same distributions but
not the same random stream: the sampler restores its state from the newest complete trial.)
One simulation per batch, so it is for cheap envs; the benchmark puts it beside
:class:`agents.cmaes.CmaEs` (``python -m agents.benchmark --problems lti-24 --agents cmaes
optuna-cmaes``).
"""

from __future__ import annotations

import numpy as np

from agents._checks import check_float, check_int
from agents.base import Agent, CountingEvaluator

__all__ = ["OptunaCmaEs"]


class OptunaCmaEs(Agent):
    """Optuna's ``CmaEsSampler`` with its defaults, asked and told one trial at a time.

    Parameters
    ----------
    popsize : int, optional
        Population; default Optuna's ``4 + floor(3 ln param_dim)``.
    sigma0 : float, optional
        Initial step size in the unit box; default Optuna's (a sixth of the box width).
    """

    name = "optuna-cmaes"

    def __init__(self, *, popsize: int | None = None, sigma0: float | None = None) -> None:
        self.popsize = None if popsize is None else check_int(popsize, "popsize", 2)
        self.sigma0 = None if sigma0 is None else check_float(sigma0, "sigma0", 0.0, open_low=True)

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        import warnings

        import optuna
        from optuna.distributions import FloatDistribution

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        dim = evaluator.param_dim
        with warnings.catch_warnings():  # sigma0 is deprecated since Optuna 4.9, still honoured
            warnings.filterwarnings("ignore", category=FutureWarning)
            sampler = optuna.samplers.CmaEsSampler(
                popsize=self.popsize, seed=seed, warn_independent_sampling=False,
                **({} if self.sigma0 is None else {"sigma0": self.sigma0}))
        study = optuna.create_study(direction="maximize", sampler=sampler)
        dists = {f"p{i}": FloatDistribution(-1.0, 1.0) for i in range(dim)}
        while evaluator.remaining > 0:
            trial = study.ask(dists)
            value = evaluator.evaluate(np.array([[trial.params[f"p{i}"] for i in range(dim)]]))[0]
            study.tell(trial, float(value))
