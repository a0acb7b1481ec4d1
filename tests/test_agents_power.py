"""The structure-exploiting agents: power / Lanczos, gradient ascent, model seeding."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

import agents
from agents.problems import problem
from agents.seeding import model_worst_case
from lftgym.envs import ErrorGain
from lftgym.envs.uas_gradients import UASAdjoint
from lftgym.errors import ConfigError


@pytest.fixture(scope="module")
def lti24():
    prob = problem("lti-24")
    env = prob.make()
    return prob, env, prob.exact_gain(env)


def test_power_reaches_the_exact_gain_within_50_simulations(lti24):
    _, env, exact = lti24
    for seed in range(3):
        result = agents.make("power").run(env, 50, seed=seed)
        assert result.extras["method"] == "lanczos" and result.n_simulations <= 50
        assert result.best_objective >= 0.999 * exact
        assert result.best_objective <= exact * (1 + 1e-9)
        assert result.extras["ritz_value"] == pytest.approx(exact, rel=1e-9)
        assert env.evaluate(result.best_params)[0] == pytest.approx(result.best_objective, rel=1e-12)


def test_cost_accounting_charges_every_adjoint(lti24):
    _, env, _ = lti24
    result = agents.make("power").run(env, 9, seed=0)
    kinds = [e.info["kind"] for e in result.evaluations]
    # 4 iterations of (forward, adjoint) at gradient_cost 2, then the final Ritz vector's run
    assert kinds == ["forward", "adjoint"] * 4 + ["forward"]
    assert result.extras["gradient_cost"] == 2 and result.n_simulations == 9
    for e in result.evaluations:        # every entry replays: its objective is its params' value
        assert env.evaluate(np.array(e.params))[0] == pytest.approx(e.objective, rel=1e-12)
    assert all(np.max(np.abs(e.params)) <= 1.0 for e in result.evaluations)
    small = ErrorGain(pair="small", system="duffing", n_segments=3, segment_steps=4)
    result = agents.make("gradient", method="adam").run(small, 15, seed=1)
    kinds = [e.info["kind"] for e in result.evaluations]
    assert kinds == (["forward"] + ["adjoint"] * 6) * 2 and result.n_simulations == 14


def test_bad_input_is_refused_before_anything_runs(lti24, monkeypatch):
    _, env, _ = lti24
    calls = []
    monkeypatch.setattr(env.pair, "simulate", lambda *a, **k: calls.append(1))
    for name in ("power", "gradient"):
        with pytest.raises(ConfigError, match="below one") as info:
            agents.make(name).run(env, 1, seed=0)
        assert "\n" not in str(info.value)
        with pytest.raises(ConfigError, match="no exact gradient"):
            agents.make(name).run(QuadraticEnv(), 100, seed=0)
    assert calls == []
    with pytest.raises(ConfigError, match="lanczos"):
        agents.make("power", method="lanczos").run(problem("pendulum").make(), 20)
    with pytest.raises(ConfigError, match="method"):
        agents.make("gradient", method="newton")


def test_gradient_ascent_reaches_the_exact_gain_and_replays(lti24):
    _, env, exact = lti24
    first = agents.make("gradient", starts=2).run(env, 200, seed=3)
    assert first.best_objective >= 0.99 * exact
    again = agents.make("gradient", starts=2).run(env, 200, seed=3)
    np.testing.assert_array_equal(first.objectives, again.objectives)
    assert first.extras["starts_run"] == 2


def test_power_iteration_on_a_nonlinear_pair_improves_on_its_start():
    env = ErrorGain(pair="small", system="duffing", n_segments=4, segment_steps=5)
    result = agents.make("power").run(env, 70, seed=0)
    assert result.extras["method"] == "power" and result.n_simulations <= 70
    forwards = [e for e in result.evaluations if e.info["kind"] == "forward"]
    assert result.best_objective > 1.2 * forwards[0].objective
    assert env.evaluate(result.best_params)[0] == pytest.approx(result.best_objective, rel=1e-12)


def test_model_seeding(lti24):
    prob, env, exact = lti24
    params, ratio = model_worst_case(env, "pair")      # the exact model: the exact worst case
    assert ratio == pytest.approx(exact, rel=1e-9)
    assert env.evaluate(params)[0] == pytest.approx(exact, rel=1e-9)
    params, ratio = model_worst_case(env, prob.seed_model())    # a model with 3 % modal errors
    seeded = env.evaluate(params)[0]
    assert 0.99 * exact < seeded < exact and ratio != pytest.approx(seeded, rel=1e-6)
    result = agents.make("seeded", agent="cmaes", model=prob.seed_model()).run(env, 12, seed=0)
    assert result.evaluations[0].params == pytest.approx(params.tolist())
    assert result.curve[0] == pytest.approx(seeded) and result.n_simulations == 12
    assert result.extras["seed_as_start"] and result.extras["inner_agent"] == "cmaes"
    with pytest.raises(ConfigError, match="linear pair"):
        model_worst_case(problem("pendulum").make(), "pair")


def test_power_shrinks_iterates_that_leave_the_envelope():
    short = {"n_segments": 3, "segment_steps": 10}
    bounds = ErrorGain(pair="uas", **short).pair.default_bounds
    env = ErrorGain(pair="uas", signals={n: (5.0 * lo, 5.0 * hi) for n, (lo, hi) in bounds.items()},
                    **short)
    result = agents.make("power", starts=1).run(env, 45, seed=0)      # one iterate: its runs in order
    forwards = [e for e in result.evaluations if e.info["kind"] == "forward"]
    assert result.extras["method"] == "power" and result.extras["gradient_cost"] == UASAdjoint(env.pair).gradient_cost
    assert forwards[0].info["ended"]               # the random start leaves H
    shrunk = [(a, b) for a, b in pairwise(forwards) if a.info["ended"]]
    assert shrunk and all(np.max(np.abs(b.params)) == pytest.approx(0.7 * np.max(np.abs(a.params)))
                          for a, b in shrunk)
    assert any(not e.info["ended"] for e in forwards)


def test_seeded_power_refuses_a_budget_without_room_for_an_iteration():
    from lftgym.envs import lti_error_gain
    rng = np.random.default_rng(0)
    A = np.diag([0.9, 0.5])
    B, C = rng.normal(size=(2, 1)), rng.normal(size=(1, 2))
    env = lti_error_gain((A, B, C, np.zeros((1, 1))), (0.8 * A, B, C, np.zeros((1, 1))), 4, 3)
    with pytest.raises(ConfigError, match="seed's run plus one power iteration \\(3 simulations"):
        agents.make("seeded", agent="power", model="pair").run(env, 2, seed=0)
    assert agents.make("seeded", agent="power", model="pair").run(env, 3, seed=0).n_simulations == 3


def test_block_power_iteration_runs_its_starts_together_and_stops_on_the_rule():
    env = ErrorGain(pair="small", system="duffing", n_segments=4, segment_steps=5)
    cost = env.pair.gradient_cost
    result = agents.make("power", starts=3, tol=1e-4, window=3).run(env, 3000, seed=0)
    ex = result.extras
    assert ex["stop"] == "converged" and ex["converged"] and ex["starts_converged"] == 3
    assert ex["simulations"] == result.n_simulations < 3000
    for values in ex["values"]:             # the rule, checked on the recorded curves
        last = values[-4:]
        assert len(values) >= 4 and max(last) - min(last) <= 1e-4 * last[-1]
    kinds = [e.info["kind"] for e in result.evaluations]
    assert kinds[:3 + 3 * (cost - 1)] == ["forward"] * 3 + ["adjoint"] * 3 * (cost - 1)   # one batch
    assert result.best_objective >= max(max(v) for v in ex["values"])      # restarts may have found more
    short = agents.make("power", starts=3).run(env, 2 * 3 * cost, seed=0)
    assert short.extras["stop"] == "budget" and not short.extras["converged"]
    assert short.extras["simulations"] == short.n_simulations <= 2 * 3 * cost


@pytest.mark.parametrize("method", ["lbfgsb", "adam"])
def test_gradient_ascent_stops_on_the_rule_and_says_so(method):
    env = ErrorGain(pair="small", system="duffing", n_segments=4, segment_steps=5)
    result = agents.make("gradient", method=method, starts=2, tol=1e-4).run(env, 4000, seed=0)
    ex = result.extras
    assert ex["stop"] == "converged" and ex["converged"] and ex["starts_run"] == 2
    assert ex["simulations"] == result.n_simulations < 4000
    for values in ex["values"]:
        assert len(values) >= 4 and max(values[-4:]) - min(values[-4:]) <= 1e-4 * abs(values[-1])
    short = agents.make("gradient", method=method, starts=2).run(env, 4 * env.pair.gradient_cost, seed=0)
    assert short.extras["stop"] == "budget" and not short.extras["converged"]
