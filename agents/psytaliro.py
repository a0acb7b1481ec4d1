"""PSY-TaLiRo's optimisers as peer agents (optional extra ``lftgym[psytaliro]``).

``psy-uniform`` (``staliro.optimizers.UniformRandom``) and ``psy-annealing``
(``staliro.optimizers.DualAnnealing``, SciPy's generalised simulated annealing) minimise the cost
``-objective`` of the same env through PSY-TaLiRo's cost-function interface (``staliro.costfunc``
over static inputs ``p0 .. p{P-1}`` in [-1, 1]); every cost evaluation is one simulation of our
counting evaluator, so the budget and the result format are those of every other agent. SciPy's
``maxfun`` is a soft limit, so the run is stopped when the budget is spent.
"""

from __future__ import annotations

import numpy as np

from agents.base import Agent, CountingEvaluator
from lftgym.errors import ConfigError

OPTIMIZERS = ("uniform-random", "dual-annealing")


class _BudgetSpent(Exception):
    """Raised inside PSY-TaLiRo's loop to stop it when the budget is spent."""


def _import_staliro():
    try:
        import staliro
        from staliro import optimizers
    except ImportError as exc:
        raise ConfigError("the PSY-TaLiRo peer needs the optional psy-taliro package: "
                          "pip install 'lftgym[psytaliro]'") from exc
    return staliro, optimizers


class PsyTaliro(Agent):
    """Run one PSY-TaLiRo optimiser on the env's objective (cost ``-objective``).

    Parameters
    ----------
    optimizer : {"uniform-random", "dual-annealing"}
        The PSY-TaLiRo optimiser.
    """

    def __init__(self, *, optimizer: str = "dual-annealing") -> None:
        if optimizer not in OPTIMIZERS:
            raise ConfigError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        _import_staliro()
        self.optimizer = optimizer

    @property
    def name(self) -> str:  # type: ignore[override]
        return "psy-uniform" if self.optimizer == "uniform-random" else "psy-annealing"

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        staliro, optimizers = _import_staliro()
        dim = evaluator.param_dim
        names = [f"p{i}" for i in range(dim)]

        @staliro.costfunc
        def cost(inputs) -> float:
            if evaluator.remaining <= 0:
                raise _BudgetSpent
            p = np.array([inputs.static[n] for n in names])
            return -float(evaluator.evaluate(p[None])[0])

        opt = optimizers.UniformRandom() if self.optimizer == "uniform-random" else optimizers.DualAnnealing()
        options = staliro.TestOptions(static_inputs={n: (-1.0, 1.0) for n in names},
                                      iterations=evaluator.budget, runs=1,
                                      seed=1 + (0 if seed is None else int(seed)))
        try:
            staliro.staliro(cost, opt, options)
        except _BudgetSpent:
            pass
