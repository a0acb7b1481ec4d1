"""Native batched vector versions of the falsification environments (one numpy batch for all).

All sub-environments are rows of one :class:`lftgym.envs.base.Rollout`, so a step simulates every
sub-environment's next segment in one vectorised call. Sub-environments share the unsearched
randomness (common random numbers: the same turbulence and noise for every row, as in
``evaluate``), so row i's objective equals ``evaluate`` of the actions it was given. Autoreset
follows Gymnasium's ``NEXT_STEP`` mode: after a sub-environment's episode ends, its next action is
ignored, and that step returns its reset observation with reward 0.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from lftgym.envs.base import FalsificationEnv, Rollout
from lftgym.errors import ConfigError


class FalsificationVectorEnv(VectorEnv):
    """``num_envs`` copies of a falsification environment simulated as one batch.

    Parameters
    ----------
    env : FalsificationEnv
        The single environment whose hooks are run (its settings define every sub-environment).
    num_envs : int
        Number of sub-environments.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, env: FalsificationEnv, num_envs: int) -> None:
        if int(num_envs) < 1:
            raise ConfigError(f"num_envs must be at least 1, got {num_envs}")
        self.env = env
        self.num_envs = int(num_envs)
        self.single_action_space = env.action_space
        self.single_observation_space = env.observation_space
        self.action_space = batch_space(env.action_space, self.num_envs)
        self.observation_space = batch_space(env.observation_space, self.num_envs)
        self.param_dim, self.n_segments, self.action_dim = env.param_dim, env.n_segments, env.action_dim
        self._rollout: Rollout | None = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def evaluate(self, params, *, seed: int | None = None, return_info: bool = False):
        """The black-box entry point of the underlying environment (same contract)."""
        return self.env.evaluate(params, seed=seed, return_info=return_info)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every sub-environment; ``seed`` (an int, or a list whose first entry is used:
        the noise is common to all rows) replaces the noise seed."""
        if isinstance(seed, (list, tuple)):
            seed = seed[0] if seed else None
        if seed is not None:
            self._np_random_seed = int(seed)
            self.env.noise_seed = int(seed)
        self._rollout = self.env.rollout(self.num_envs, collect=self.env.collect_samples)
        self._autoreset[:] = False
        infos = self._infos([self._rollout.info(i, False) for i in range(self.num_envs)])
        return self._rollout.observation(), infos

    def _infos(self, rows: list[dict]) -> dict:
        """Gymnasium's vector info dict; ``"samples"`` (sizes differ per row) as an object array."""
        infos: dict = {}
        samples = np.full(self.num_envs, None, dtype=object)
        for i, info in enumerate(rows):
            if "samples" in info:
                samples[i] = info.pop("samples")
            infos = self._add_info(infos, info, i)
        mask = np.array([s is not None for s in samples])
        if mask.any():
            infos["samples"], infos["_samples"] = samples, mask
        return infos

    def step(self, actions):
        if self._rollout is None:
            raise ConfigError("call reset() before step()")
        ro = self._rollout
        restart = self._autoreset.copy()
        ro.reset_rows(restart)
        rewards = ro.advance(np.asarray(actions, dtype=float), active=~restart)
        terminated = ro.done & ~restart
        infos = self._infos([ro.info(i, bool(terminated[i])) for i in range(self.num_envs)])
        self._autoreset = terminated.copy()
        return (ro.observation(), rewards.astype(np.float64), terminated,
                np.zeros(self.num_envs, dtype=bool), infos)


def error_gain_vector(num_envs: int = 1, **kwargs) -> FalsificationVectorEnv:
    """Vector entry point of ``lftgym/ErrorGain-v0`` (keyword arguments as for ErrorGain)."""
    from lftgym.envs.error_gain import ErrorGain
    return FalsificationVectorEnv(ErrorGain(**kwargs), num_envs)


def coverage_vector(num_envs: int = 1, **kwargs) -> FalsificationVectorEnv:
    """Vector entry point of ``lftgym/Coverage-v0`` (keyword arguments as for Coverage)."""
    from lftgym.envs.coverage import Coverage
    return FalsificationVectorEnv(Coverage(**kwargs), num_envs)
