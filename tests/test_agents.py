"""Black-box agents: registry, budget accounting, known optima, replay, results and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

import agents
from agents.base import BudgetExceeded, CountingEvaluator, FalsificationResult
from lftgym.errors import ConfigError, ShapeError

BLACK_BOX = {
    "monte-carlo": {},
    "quasi-random": {},
    "quasi-random-sobol": {"method": "sobol"},
    "cmaes": {},
    "staliro-sa": {"threshold": 0.999, "stop_on_falsification": False},
    "staliro-ce": {"threshold": 0.999, "stop_on_falsification": False},
}


def _make(key: str):
    name = "quasi-random" if key == "quasi-random-sobol" else key
    return agents.make(name, **BLACK_BOX[key])


class CountingQuadratic(QuadraticEnv):
    """Counts the rows it simulates, independently of the agents' own accounting."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.rows = 0

    def evaluate(self, params, **kwargs):
        self.rows += np.atleast_2d(params).shape[0]
        return super().evaluate(params, **kwargs)


# known optimum: where each agent reaches it at a tiny budget
FINDS = [  # (agent, env kwargs, budget, tolerance on the objective, tolerance on the parameters)
    ("monte-carlo", {"n_segments": 1, "action_dim": 2}, 500, 1e-2, 0.15),
    ("quasi-random", {"n_segments": 1, "action_dim": 2}, 500, 1e-2, 0.15),
    ("quasi-random-sobol", {"n_segments": 1, "action_dim": 2}, 512, 1e-2, 0.15),
    ("cmaes", {}, 300, 1e-4, 0.05),
    ("staliro-sa", {}, 300, 1e-3, 0.15),
    ("staliro-ce", {"n_segments": 2, "action_dim": 2}, 300, 1e-3, 0.1),
]


@pytest.mark.parametrize("key, env_kwargs, budget, tol, ptol", FINDS, ids=[f[0] for f in FINDS])
def test_agent_finds_known_optimum(key, env_kwargs, budget, tol, ptol):
    env = QuadraticEnv(**env_kwargs)
    result = _make(key).run(env, budget, seed=0)
    assert result.best_objective >= 1.0 - tol
    assert np.max(np.abs(result.best_params - env.optimum)) < ptol
    # the reported best replays exactly through the env
    assert env.evaluate(result.best_params)[0] == pytest.approx(result.best_objective, abs=1e-12)


@pytest.mark.parametrize("key", list(BLACK_BOX))
def test_same_seed_replays_and_budget_is_exact(key):
    env = CountingQuadratic()
    first = _make(key).run(env, 37, seed=3)
    assert env.rows == first.n_simulations == 37  # spends the whole budget, no more
    assert first.n_training_simulations == 0 and first.n_search_simulations == 37
    again = _make(key).run(env, 37, seed=3)
    np.testing.assert_array_equal(again.curve, first.curve)
    np.testing.assert_array_equal(again.best_params, first.best_params)
    other = _make(key).run(env, 37, seed=4)
    assert not np.array_equal(other.curve, first.curve)
    # the curve is the running maximum of the recorded objectives
    np.testing.assert_array_equal(first.curve, np.maximum.accumulate(first.objectives))


@pytest.mark.parametrize("budget", [0, -3, 2.5, True])
def test_bad_budget_is_refused(budget):
    with pytest.raises(ConfigError, match="budget"):
        agents.make("monte-carlo").run(QuadraticEnv(), budget, seed=0)


def test_unknown_agent_lists_known_names():
    with pytest.raises(ConfigError) as info:
        agents.make("hill-climber")
    for name in ("monte-carlo", "quasi-random", "cmaes", "staliro-sa", "staliro-ce", "ppo", "sac"):
        assert name in str(info.value)


def test_counting_evaluator_refuses_beyond_budget():
    env = CountingQuadratic()
    result = FalsificationResult(agent="t", seed=0, budget=3)
    ev = CountingEvaluator(env, result)
    ev.evaluate(np.zeros((2, env.param_dim)))
    with pytest.raises(BudgetExceeded, match="at most 1"):
        ev.evaluate(np.zeros((2, env.param_dim)))
    assert env.rows == 2 and result.n_simulations == 2 and ev.remaining == 1
    ev.evaluate(np.zeros(env.param_dim))
    with pytest.raises(BudgetExceeded):
        ev.reserve(1)


def test_counting_evaluator_rejects_bad_batches_before_spending():
    env = CountingQuadratic()
    ev = CountingEvaluator(env, FalsificationResult(agent="t", seed=0, budget=5))
    for bad, match in ((np.zeros((0, env.param_dim)), "empty batch"), (np.zeros((2, env.param_dim + 1)), "shape"),
                       (np.full((1, env.param_dim), np.nan), "NaN"), (np.zeros((1, env.param_dim), complex), "real")):
        with pytest.raises(ShapeError, match=match):
            ev.evaluate(bad)
    assert ev.used == 0 and env.rows == 0


def test_result_round_trips_through_json(tmp_path):
    env = QuadraticEnv()
    result = agents.make("staliro-sa", threshold=0.9).run(env, 25, seed=1)
    loaded = FalsificationResult.load(result.save(tmp_path / "r.json"))
    np.testing.assert_array_equal(loaded.curve, result.curve)
    np.testing.assert_array_equal(loaded.best_params, result.best_params)
    assert loaded.extras == result.extras and loaded.seed == 1 and loaded.budget == 25
    assert loaded.evaluations[0].info["robustness"] == result.evaluations[0].info["robustness"]


def test_staliro_reports_when_it_falsified():
    env = QuadraticEnv()
    for name in ("staliro-sa", "staliro-ce"):
        result = agents.make(name, threshold=0.95).run(env, 200, seed=0)
        first = int(np.flatnonzero(result.objectives > 0.95)[0])  # independent: objective > d
        assert result.extras["falsified"] and result.extras["falsified_at"] == first
        assert result.extras["best_robustness"] == pytest.approx(0.95 - result.best_objective)
        if name == "staliro-sa":  # one simulation per iteration: stops right at the falsification
            assert result.n_simulations == first + 1
    unreachable = agents.make("staliro-sa", threshold=2.0).run(env, 30, seed=0)
    assert not unreachable.extras["falsified"] and unreachable.extras["falsified_at"] is None
    assert unreachable.n_simulations == 30


def test_staliro_spec_over_missing_signal():
    with pytest.raises(ConfigError, match="'altitude'.*available: error, objective, u, y"):
        agents.make("staliro-sa", spec="always[0,inf](altitude > 0)").run(QuadraticEnv(), 5, seed=0)
    with pytest.raises(ConfigError, match="spec.*threshold"):
        agents.make("staliro-ce")


def test_staliro_spec_over_signals():
    # robustness of always(y < 0.01): 0.01 - max_k y_k, with y_k the per-segment squared error
    env = QuadraticEnv()
    result = agents.make("staliro-ce", spec="always[0,inf](y < 0.01)",
                         stop_on_falsification=False).run(env, 80, seed=2)
    for e in result.evaluations[:5]:
        y = env.evaluate(np.array(e.params), return_info=True)[1][0]["samples"]["y"][:, 0]
        assert e.info["robustness"] == pytest.approx(0.01 - y.max())


def test_cmaes_on_lti_pair_reaches_exact_gain():
    from agents.problems import problem

    prob = problem("lti-8")
    env = prob.make()
    exact = prob.exact_gain(env)
    result = agents.make("cmaes").run(env, 300, seed=0)
    assert 0.99 * exact <= result.best_objective <= exact * (1 + 1e-9)
    mc = agents.make("monte-carlo").run(env, 300, seed=0)
    assert mc.best_objective <= exact * (1 + 1e-9)


def test_json_form_has_no_non_standard_numbers_inside_arrays():
    import json

    from agents.base import jsonable

    data = jsonable({"curve": np.array([-np.inf, 1.0, np.nan]), "best": np.float64(np.inf)})
    assert json.loads(json.dumps(data, allow_nan=False)) == {"curve": [-1e308, 1.0, None], "best": 1e308}
    readable = jsonable({"gamma": np.array([np.inf, -np.inf])}, infinity="inf")
    assert readable == {"gamma": ["inf", "-inf"]}
