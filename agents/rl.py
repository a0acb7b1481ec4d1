"""Reinforcement-learning falsifiers: stable-baselines3 PPO, SAC and TD3 on the sequential envs.

One episode of a falsification env is one simulation whose rewards telescope to its objective, so
an RL agent learns a policy that chooses the next segment of the searched signals from what the
simulation has shown so far. Every training episode is a simulation and is counted toward the
budget (phase ``"training"``); then the trained policy is rolled out (the first
``deterministic_rollouts`` deterministically, the rest stochastically), each rollout one
simulation (phase ``"search"``). The env's noise is its fixed ``noise_seed`` throughout (the seeds
that SB3 passes to ``reset`` are dropped), so RL agents face the same objective as the black-box
agents.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents.base import Agent, BudgetExceeded, CountingEvaluator, _strip_params, check_int, env_dims
from lftgym.envs.base import FalsificationEnv
from lftgym.errors import ConfigError

_ACTION_SPACES = {
    "ppo": (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary),
    "sac": (spaces.Box,),
    "td3": (spaces.Box,),
}


def algorithm_class(algo: str):
    """The stable-baselines3 class of ``algo`` (``ppo``, ``sac`` or ``td3``)."""
    import stable_baselines3 as sb3

    classes = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}
    if algo not in classes:
        raise ConfigError(f"unknown RL algorithm {algo!r}; use one of {sorted(classes)}")
    return classes[algo]


def check_algo_kwargs(algo: str, algo_kwargs) -> dict:
    """``algo_kwargs`` as a dict, unless it is not one or names a keyword that the SB3 class of
    ``algo`` does not take (ConfigError naming them and the ones it takes)."""
    import inspect

    if not isinstance(algo_kwargs, dict):
        raise ConfigError(f"algo_kwargs must be a dict of keyword arguments of the SB3 class, got "
                          f"{algo_kwargs!r}")
    cls = algorithm_class(algo)
    known = {p for p in inspect.signature(cls.__init__).parameters
             if not p.startswith("_")} - {"self", "policy", "env"}
    unknown = sorted(set(algo_kwargs) - known)
    if unknown:
        raise ConfigError(f"algo_kwargs: {cls.__name__} takes no {', '.join(map(repr, unknown))}; "
                          f"it takes {', '.join(sorted(known))}")
    return dict(algo_kwargs)


def check_action_space(algo: str, action_space: spaces.Space) -> None:
    """Raise :class:`ConfigError` if ``algo`` cannot act in ``action_space``."""
    allowed = _ACTION_SPACES[algo]
    if not isinstance(action_space, allowed):
        names = ", ".join(cls.__name__ for cls in allowed)
        fits = sorted(a for a, s in _ACTION_SPACES.items() if isinstance(action_space, s))
        raise ConfigError(f"{algo} needs an action space of type {names}; the env has {action_space}"
                          + (f"; use {' or '.join(fits)}" if fits else ""))


class CountingEnv(gym.Wrapper):
    """Counts each episode as one simulation of ``evaluator`` and records it when it ends.

    The simulation is reserved at the episode's first step (so a reset alone costs nothing), which
    raises :class:`~agents.base.BudgetExceeded` when the budget is spent; the final step's info
    (``objective``, ``params``) becomes the recorded evaluation.
    """

    def __init__(self, env: gym.Env, evaluator: CountingEvaluator, *, phase: str = "training") -> None:
        super().__init__(env)
        self.evaluator = evaluator
        self.phase = phase
        self._start: float | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._start = None
        return self.env.reset(options=options)

    def step(self, action):
        if self._start is None:
            self.evaluator.reserve(1)
            self._start = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            if "objective" not in info or "params" not in info:
                raise ConfigError("the env's final info lacks 'objective' or 'params'; it does not "
                                  "follow the falsification-environment contract")
            self.evaluator.record(info["params"], info["objective"], time.perf_counter() - self._start,
                                  _strip_params(info), phase=self.phase)
            self._start = None
        return obs, reward, terminated, truncated, info


def _largest_divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


class RLAgent(Agent):
    """Train an SB3 agent on the sequential env, then falsify with rollouts of its policy.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
        The stable-baselines3 algorithm.
    train_fraction : float
        Fraction of the budget spent on training episodes (when ``train_episodes`` is not given).
    train_episodes : int, optional
        Training episodes; must leave at least one simulation of the budget for a rollout.
    deterministic_rollouts : int
        Rollouts of the deterministic policy (the rest of the budget: stochastic ones).
    rollout_noise : float
        TD3 only: standard deviation of the Gaussian action noise of its stochastic rollouts (its
        policy is deterministic).
    algo_kwargs : dict, optional
        Keyword arguments of the SB3 constructor, overriding the small-budget defaults
        (PPO: ``n_steps`` = a few episodes, ``gamma=1``; SAC/TD3: ``learning_starts`` a quarter
        of the training steps at most 100, a replay buffer as large as the training).
    device : str
        Torch device.

    Attributes
    ----------
    model_ : stable_baselines3 model
        The trained model of the last run.
    """

    def __init__(self, *, algo: str = "ppo", train_fraction: float = 0.5,
                 train_episodes: int | None = None, deterministic_rollouts: int = 1,
                 rollout_noise: float = 0.1, algo_kwargs: dict | None = None,
                 device: str = "cpu") -> None:
        algorithm_class(algo)
        if not 0 <= train_fraction < 1:
            raise ConfigError(f"train_fraction must be in [0, 1), got {train_fraction}")
        if train_episodes is not None:
            check_int(train_episodes, "train_episodes", 0)
        self.algo = algo
        self.train_fraction = float(train_fraction)
        self.train_episodes = train_episodes
        self.deterministic_rollouts = int(deterministic_rollouts)
        self.rollout_noise = float(rollout_noise)
        self.algo_kwargs = check_algo_kwargs(algo, algo_kwargs or {})
        self.device = device

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.algo

    def _n_train(self, budget: int) -> int:
        n = self.train_episodes if self.train_episodes is not None else int(self.train_fraction * budget)
        if n >= budget:
            raise ConfigError(f"train_episodes={n} leaves none of the budget {budget} for the "
                              "falsification rollouts; raise the budget or train less")
        return n

    def _kwargs(self, n_train: int, n_segments: int) -> dict:
        if self.algo == "ppo":
            episodes = int(np.clip(n_train // 10, 1, 16))
            n_steps = max(2, n_segments * episodes)
            kwargs = {"n_steps": n_steps, "batch_size": _largest_divisor_at_most(n_steps, 64),
                      "gamma": 1.0}
        else:
            steps = max(1, n_train * n_segments)
            kwargs = {"learning_starts": int(min(100, max(1, steps // 4))),
                      "buffer_size": steps + 1, "batch_size": int(min(256, max(1, steps // 4)))}
        kwargs.update(self.algo_kwargs)
        return kwargs

    def _make_model(self, env: gym.Env, n_train: int, n_segments: int, seed: int | None):
        cls = algorithm_class(self.algo)
        policy = "MultiInputPolicy" if isinstance(env.observation_space, spaces.Dict) else "MlpPolicy"
        kwargs = self._kwargs(n_train, n_segments)
        try:
            model = cls(policy, env, seed=seed, device=self.device, verbose=0, **kwargs)
        except (AssertionError, TypeError, ValueError) as exc:  # a value SB3 refused
            text = (str(exc).strip().splitlines() or [""])[0]
            raise ConfigError(f"algo_kwargs {self.algo_kwargs}: {cls.__name__} cannot be made with "
                              f"them ({type(exc).__name__}{': ' + text if text else ''}); see "
                              f"help(stable_baselines3.{cls.__name__})") from exc
        # a logger without outputs: SB3's default makes a folder under /tmp for every model
        from stable_baselines3.common.logger import Logger
        model.set_logger(Logger(folder=None, output_formats=[]))
        return model

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        check_action_space(self.algo, env.action_space)
        n_segments = env_dims(env)[1]
        n_train = self._n_train(evaluator.budget)
        result = evaluator.result

        class StopAfterEpisodes(BaseCallback):
            def _on_step(self) -> bool:
                return result.n_training_simulations < n_train

        train_env = CountingEnv(env, evaluator, phase="training")
        self.model_ = model = self._make_model(train_env, max(n_train, 1), n_segments, seed)
        if n_train > 0:
            # the callback stops after exactly n_train episodes; total_timesteps only bounds it
            model.learn(total_timesteps=4 * n_train * n_segments + 4096,
                        callback=StopAfterEpisodes())
        if result.n_training_simulations != n_train:
            raise BudgetExceeded(f"training ran {result.n_training_simulations} episodes instead of "
                                 f"{n_train}; episodes may be longer than n_segments")
        self._rollouts(env, evaluator, seed)
        result.extras.update(train_episodes=n_train, rollouts=result.n_search_simulations)

    def _rollouts(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        rng = np.random.default_rng(None if seed is None else [seed, 1])
        noise = self.rollout_noise if self.algo == "td3" else 0.0
        policy_rollouts(self.model_, env, evaluator, rng, deterministic=self.deterministic_rollouts,
                        noise=noise)


def act(model, obs: np.ndarray, deterministic: bool, rng: np.random.Generator, noise: float = 0.0) -> np.ndarray:
    """The actions of an SB3 ``model`` for a batch of observations; stochastic ones of a
    deterministic policy (TD3) get Gaussian noise of standard deviation ``noise``."""
    action, _ = model.predict(obs, deterministic=deterministic)
    if not deterministic and noise > 0:
        action = np.clip(action + noise * rng.standard_normal(np.shape(action)), -1.0, 1.0).astype(np.float32)
    return action


def policy_rollouts(model, env, evaluator: CountingEvaluator, rng: np.random.Generator, *,
                    deterministic: int = 1, noise: float = 0.0, n: int | None = None) -> None:
    """``n`` rollouts (default: the rest of the budget) of an SB3 policy, one simulation each.

    The first ``deterministic`` are rollouts of the deterministic policy, the others stochastic.
    On a :class:`~lftgym.envs.base.FalsificationEnv` all rollouts run as one batch (each row is
    one episode, its observations the ones ``step`` would give); other envs are stepped. Each is
    recorded in ``evaluator`` (phase ``"search"``) as a simulation of the env the evaluator counts
    for, which may be another view of the same simulation (``env`` a
    :class:`~lftgym.envs.response.ResponseView` of it).
    """
    n = evaluator.remaining if n is None else n
    base = env.unwrapped
    if isinstance(base, FalsificationEnv):
        evaluator.reserve(n)
        start = time.perf_counter()
        ro = base.rollout(n)
        det = np.arange(n) < deterministic
        while not ro.done.all():
            obs = ro.observation()
            actions = np.zeros((n, base.action_dim))
            for rows, is_det in ((det, True), (~det, False)):
                if rows.any():
                    actions[rows] = act(model, obs[rows], is_det, rng, noise)
            ro.advance(actions)
        wall = (time.perf_counter() - start) / n
        for i in range(n):
            info = ro.info(i, True)
            evaluator.record(info["params"], info["objective"], wall, _strip_params(info),
                             phase="search")
        return
    rollout_env = CountingEnv(env, evaluator, phase="search")
    for i in range(n):
        obs, _ = rollout_env.reset()
        done = False
        while not done:
            obs, _, terminated, truncated, _ = rollout_env.step(act(model, obs, i < deterministic, rng, noise))
            done = terminated or truncated
