"""Test doubles for the agent tests: tiny falsification envs with a known optimum.

They follow the falsification-environment contract (evaluate, param_dim, n_segments, action_dim,
telescoping rewards, a final info with objective, params and per-sample signals).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class QuadraticEnv(gym.Env):
    """Objective ``1 - ||p - p*||^2 / param_dim`` (maximum 1 at ``p*``), one segment per step.

    The final info carries ``samples = {"y": (n_segments, 1), "u": (n_segments, action_dim)}``
    with ``y_k = ||a_k - p*_k||^2`` and ``u_k = a_k``.
    """

    metadata = {"render_modes": []}

    def __init__(self, *, n_segments: int = 3, action_dim: int = 2, optimum=None) -> None:
        self.n_segments, self.action_dim = n_segments, action_dim
        self.param_dim = n_segments * action_dim
        if optimum is None:
            optimum = 0.6 * np.sin(1.0 + np.arange(self.param_dim))
        self.optimum = np.asarray(optimum, dtype=float)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (1 + action_dim,), np.float32)
        self.n_steps_taken = 0

    def _errors(self, p: np.ndarray) -> np.ndarray:
        diff = p.reshape(p.shape[0], self.n_segments, self.action_dim) - self.optimum.reshape(
            self.n_segments, self.action_dim)
        return (diff**2).sum(axis=2) / self.param_dim

    def evaluate(self, params, *, seed=None, return_info=False):
        p = np.clip(np.atleast_2d(np.asarray(params, dtype=float)), -1.0, 1.0)
        err = self._errors(p)
        obj = 1.0 - err.sum(axis=1)
        if not return_info:
            return obj
        infos = [{"objective": float(o), "error": float(e.sum()), "params": row.copy(),
                  "diverged": False, "left_envelope": False,
                  "samples": {"y": e[:, None], "u": row.reshape(self.n_segments, self.action_dim)}}
                 for o, e, row in zip(obj, err, p)]
        return obj, infos

    def _obs(self) -> np.ndarray:
        last = self._actions[-1] if self._actions else np.zeros(self.action_dim)
        return np.concatenate([[self._k / self.n_segments], last]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._k, self._actions = 0, []
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        self.n_steps_taken += 1
        err = ((a - self.optimum.reshape(self.n_segments, self.action_dim)[self._k]) ** 2).sum()
        reward = (1.0 if self._k == 0 else 0.0) - err / self.param_dim
        self._actions.append(a)
        self._k += 1
        done = self._k == self.n_segments
        info = {}
        if done:
            p = np.concatenate(self._actions)
            obj, infos = self.evaluate(p, return_info=True)
            info = infos[0]
        return self._obs(), float(reward), done, False, info


class DiscreteEnv(QuadraticEnv):
    """The quadratic objective with a Discrete action space (only for action-space errors)."""

    def __init__(self) -> None:
        super().__init__(n_segments=2, action_dim=1)
        self.action_space = spaces.Discrete(3)


def make_quadratic(**kwargs) -> QuadraticEnv:
    """Factory for ``module:callable`` env specs (used by the worker-process test)."""
    return QuadraticEnv(**kwargs)
