"""Model seeding: start any agent from the worst case of a known linear model of the same map.

:func:`model_worst_case` builds a shadow ErrorGain env with the searched env's parametrisation
(signals, bounds, segments, control points, interpolation, run constants) whose pair is a known
linear model ``d -> y`` (a discrete StateSpace, or ``"pair"``: the env's own pair when it is
linear), and runs the ``power`` agent on it (Lanczos, exact on a linear model; the power
iteration where ``d`` is affine in the parameters). Runs of the model are not runs of the
searched simulator and are not charged to its budget; the seed's own run is (one simulation).

:class:`Seeded` (``agents.make("seeded", agent="cmaes", model=...)``) evaluates the seed as the
first simulation, hands it to the inner agent as its start (``x0`` for ``cmaes``, ``power`` and
``gradient``) and lets it spend the rest of the budget on the same counter.
"""

from __future__ import annotations

import numpy as np

from agents.base import Agent, CountingEvaluator, check_int
from lftgym.envs.error_gain import ErrorGain
from lftgym.envs.gradients import gradient_cost
from lftgym.envs.pairs import LTIPair, as_discrete
from lftgym.errors import ConfigError
from lftgym.statespace import StateSpace


def _shadow_env(env, model) -> ErrorGain:
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, ErrorGain):
        raise ConfigError(f"model seeding needs an ErrorGain env, got {type(base).__name__}")
    pair = base.pair
    if isinstance(model, str):
        if model != "pair" or not getattr(pair, "linear", False):
            raise ConfigError(f"model={model!r}: give a discrete StateSpace (or (A, B, C, D)) of the "
                              "map d -> delta y; 'pair' works only for a linear pair")
        model = pair.error_system()
    ss = as_discrete(model, "seeding model")
    nd = len(pair.signal_names)
    if ss.nu != nd:
        raise ConfigError(f"the seeding model has {ss.nu} input(s), the pair takes {nd} signals "
                          f"{list(pair.signal_names)}")
    zero = (np.zeros((1, 1)), np.zeros((1, nd)), np.zeros((ss.ny, 1)), np.zeros((ss.ny, nd)))
    shadow = LTIPair(ss, StateSpace(*zero, ss.dt), input_names=pair.signal_names)
    shadow.initial_values = dict(pair.initial_values)
    shadow.constant_signals = tuple(pair.constant_signals)
    sig = base.signals
    bounds = {s.name: (s.lower, s.upper) for s in sig.signals}
    return ErrorGain(pair=shadow, n_segments=base.n_segments, segment_steps=sig.segment_steps,
                     signals=bounds, points=sig.points, interpolation=sig.interpolation)


def model_worst_case(env, model="pair", *, iterations: int | None = None,
                     seed: int | None = 0) -> tuple[np.ndarray, float]:
    """The worst-case parameters of a linear model of ``env``'s map, by the power agent.

    Parameters
    ----------
    env : gymnasium.Env
        The ErrorGain env to seed (possibly wrapped).
    model : StateSpace, (A, B, C, D) or "pair"
        Discrete linear model ``d -> y`` over all of the pair's signals (same sample time).
    iterations : int, optional
        Lanczos iterations on the model; default ``param_dim`` (exact on the Krylov space).
    seed : int, optional
        Seed of the power agent's random start.

    Returns
    -------
    params : array (param_dim,)
        In the box; the model's worst case in the env's parametrisation.
    ratio : float
        The model's ratio at ``params``.
    """
    from agents.power import PowerIteration

    shadow = _shadow_env(env, model)
    n = shadow.param_dim if iterations is None else check_int(iterations, "iterations", 1)
    result = PowerIteration().run(shadow, n * shadow.pair.gradient_cost + 1, seed=seed)
    return result.best_params, result.best_objective


class Seeded(Agent):
    """Any agent started from a model seed (:func:`model_worst_case`): ``agents.make("seeded")``.

    Parameters
    ----------
    agent : str
        The registered name of the inner agent.
    model : StateSpace, (A, B, C, D) or "pair"
        The known linear model of the env's map.
    iterations : int, optional
        Lanczos iterations on the model.
    **settings
        The inner agent's settings.
    """

    name = "seeded"

    def __init__(self, *, agent: str = "cmaes", model="pair", iterations: int | None = None,
                 **settings) -> None:
        from agents import NAMES

        if agent not in NAMES or agent == "seeded":
            raise ConfigError(f"unknown inner agent {agent!r}; use one of {', '.join(NAMES)}")
        self.agent = agent
        self.model = model
        self.iterations = iterations
        self.inner_settings = dict(settings)

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        from agents import make

        inner = make(self.agent, **self.inner_settings)
        if self.agent in ("power", "gradient"):
            need = 1 + gradient_cost(env)
            if evaluator.remaining < need:
                raise ConfigError(f"budget {evaluator.budget} is below the seed's run plus one {self.agent} "
                                  f"iteration ({need} simulations on this env); give at least {need}")
        params, model_ratio = model_worst_case(env, self.model, iterations=self.iterations, seed=seed)
        evaluator.evaluate(params[None, :])
        if hasattr(inner, "x0"):
            inner.x0 = [float(v) for v in params]
        evaluator.result.extras.update(seed_params=params.tolist(), seed_model_ratio=model_ratio,
                                       inner_agent=self.agent, seed_as_start=hasattr(inner, "x0"))
        if evaluator.remaining > 0:
            inner._search(env, evaluator, seed)
