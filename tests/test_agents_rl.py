"""RL agents: simulation accounting (training included), replay, rollouts, action-space errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_agents_doubles import DiscreteEnv, QuadraticEnv

import agents
from agents.rl import RLAgent
from lftgym.errors import ConfigError

torch.set_num_threads(1)

TINY = {"ppo": {"n_steps": 12, "batch_size": 12, "n_epochs": 2},
        "sac": {"learning_starts": 12, "batch_size": 16},
        "td3": {"learning_starts": 12, "batch_size": 16}}


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_rl_counts_every_simulation_and_replays(algo):
    env = QuadraticEnv(n_segments=3, action_dim=2)
    agent = agents.make(algo, train_episodes=14, algo_kwargs=TINY[algo])
    result = agent.run(env, 20, seed=5)
    assert result.n_simulations == 20 and result.n_training_simulations == 14
    assert result.n_search_simulations == 6 and result.extras["rollouts"] == 6
    assert [e.phase for e in result.evaluations] == ["training"] * 14 + ["search"] * 6
    assert env.n_steps_taken == 20 * 3  # no simulation outside the budget, none partial
    # every recorded episode is the objective of its parameters (telescoping rewards)
    replayed = env.evaluate(np.array([e.params for e in result.evaluations]))
    np.testing.assert_allclose(replayed, result.objectives, atol=1e-12)
    again = agents.make(algo, train_episodes=14, algo_kwargs=TINY[algo]).run(env, 20, seed=5)
    np.testing.assert_array_equal(again.curve, result.curve)
    np.testing.assert_array_equal(again.best_params, result.best_params)
    # rollouts: the first deterministic (repeatable from the trained policy), the others stochastic
    rollouts = np.array([e.params for e in result.evaluations[14:]])
    assert not np.allclose(rollouts[1], rollouts[2])
    obs, _ = env.reset()
    first = []
    for _ in range(3):
        action, _ = agent.model_.predict(obs, deterministic=True)
        first.append(action)
        obs, *_ = env.step(action)
    np.testing.assert_allclose(np.concatenate(first), rollouts[0], atol=1e-6)


def test_default_split_and_budget_of_one():
    env = QuadraticEnv(n_segments=2, action_dim=1)
    result = agents.make("ppo").run(env, 9, seed=0)  # half the budget trains by default
    assert (result.n_training_simulations, result.n_search_simulations) == (4, 5)
    one = agents.make("ppo").run(env, 1, seed=0)  # nothing to train on: one rollout
    assert (one.n_training_simulations, one.n_search_simulations) == (0, 1)


def test_rl_bad_input():
    with pytest.raises(ConfigError, match="sac needs an action space of type Box.*Discrete.*use ppo"):
        agents.make("sac").run(DiscreteEnv(), 10, seed=0)
    with pytest.raises(ConfigError, match="td3 needs"):
        agents.make("td3").run(DiscreteEnv(), 10, seed=0)
    with pytest.raises(ConfigError, match="leaves none of the budget"):
        agents.make("ppo", train_episodes=10).run(QuadraticEnv(), 10, seed=0)
    with pytest.raises(ConfigError, match="unknown RL algorithm"):
        RLAgent(algo="dqn")
    with pytest.raises(ConfigError, match="fixes"):
        agents.make("ppo", algo="sac")


def test_batched_rollouts_on_a_falsification_env():
    from agents.problems import make_env

    env = make_env("lti-4")  # a FalsificationEnv: the rollouts run as one batch
    agent = agents.make("ppo", train_episodes=6, deterministic_rollouts=2,
                        algo_kwargs={"n_steps": 4, "batch_size": 4, "n_epochs": 1})
    result = agent.run(env, 11, seed=0)
    assert (result.n_training_simulations, result.n_search_simulations) == (6, 5)
    params = np.array([e.params for e in result.evaluations])
    np.testing.assert_allclose(env.unwrapped.evaluate(params), result.objectives, rtol=1e-12)
    # Two deterministic rollouts: the same policy from the same start. Rows of one batch need not
    # round alike in torch's float32 layers (two identical observation rows gave actions 4.7e-10
    # apart, with activations of order 1 and float32's 6e-8); a stochastic pair is ~1 apart (std 1).
    np.testing.assert_allclose(params[6], params[7], rtol=0, atol=1e-6)
    assert len({tuple(p) for p in params[8:]}) == 3
    obs, _ = env.reset()  # the batched rows saw the observations that step gives
    for k in range(2):
        action, _ = agent.model_.predict(obs, deterministic=True)
        np.testing.assert_allclose(action, params[6, 2 * k:2 * k + 2], atol=1e-6)
        obs, *_ = env.step(action)
