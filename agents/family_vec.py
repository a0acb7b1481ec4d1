"""stable-baselines3 vectorised envs over a family: several members per batch.

:func:`family_vec_env` gives the training env of a family: for the LTI family one falsification
env whose rows are different members (:func:`lftgym.envs.family_env.stacked_env`), stepped as
one numpy batch through :class:`RolloutVecEnv`; for the others ``n_envs``
:class:`~lftgym.envs.family_env.FamilyEnv` side by side (SB3's ``DummyVecEnv``). Either way each
sub-env's episode is one simulation of a fresh member, its return the member's fraction of the
exact gain where the family has one (else its objective): the final info's ``fraction`` where
present, else its ``objective`` (the stacked env's objective is the fraction).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from lftgym.envs.base import FalsificationEnv
from lftgym.envs.family import Family, LTIFamily, make_family
from lftgym.envs.family_env import FamilyEnv, stacked_env

__all__ = ["RolloutVecEnv", "family_vec_env"]


class RolloutVecEnv(VecEnv):
    """The rows of one falsification env's batched :class:`~lftgym.envs.base.Rollout` as an SB3
    ``VecEnv``: a row whose episode ends is restarted at once (SB3's convention: the step returns
    its reset observation and ``info["terminal_observation"]``).

    Parameters
    ----------
    env : FalsificationEnv
        The env whose rollout is stepped (a stacked env draws a new member for a restarted row).
    num_envs : int
        Rows.
    """

    def __init__(self, env: FalsificationEnv, num_envs: int) -> None:
        self.env = env                 # before VecEnv's constructor, which asks for render_mode
        super().__init__(int(num_envs), env.observation_space, env.action_space)
        self._rollout = None
        self._actions: np.ndarray | None = None

    def reset(self):
        seed = self._seeds[0] if self._seeds else None
        if seed is not None and hasattr(self.env.pair, "inner") and hasattr(self.env.pair.inner, "reseed"):
            self.env.pair.inner.reseed(seed)
        self._reset_seeds()
        self._rollout = self.env.rollout(self.num_envs)
        return self._rollout.observation()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)

    def step_wait(self):
        ro = self._rollout
        rewards = ro.advance(self._actions)
        done = ro.done.copy()
        infos = [ro.info(i, bool(done[i])) for i in range(self.num_envs)]
        if done.any():
            final = ro.observation()
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = final[i]
            ro.reset_rows(done)
        return ro.observation(), rewards.astype(np.float32), done, infos

    def close(self) -> None:
        self._rollout = None

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.env, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.env, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.env, method_name)(*method_args, **method_kwargs)
                for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices


def family_vec_env(family: Family | str, *, n_envs: int, window: int | None = None, seed: int | None = None) -> VecEnv:
    """The training env of ``family`` with ``n_envs`` members per batch (module docstring)."""
    family = make_family(family)
    if isinstance(family, LTIFamily):
        env = RolloutVecEnv(stacked_env(family, window=window, seed=seed), n_envs)
    else:
        env = DummyVecEnv([lambda: FamilyEnv(family=family, window=window) for _ in range(n_envs)])
    env.seed(seed)
    return env

