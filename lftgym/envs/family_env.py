"""The envs a falsification policy is trained on: episodes on fresh members of a family.

- :class:`FamilyEnv` (any family): each ``reset`` draws a member from ``self.np_random`` and runs
  its :class:`~lftgym.envs.response.ResponseView`; rewards are divided by the member's exact
  answer where the family has one, so that an episode's return is the fraction of the exact gain
  it reached. Vectorised by running several of them side by side (a list of envs).
- :func:`stacked_env` (the LTI family): one falsification env whose rows are different members
  (:class:`LTIStack`: each row's matrices are part of its simulation state), so a batch of
  members is simulated as one numpy batch, and a row that starts a new episode draws a new
  member. Its objective is each row's fraction of its member's exact gain (the error output is
  divided by the exact gain), the same number :class:`FamilyEnv` returns for that member.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from scipy.linalg import block_diag

from lftgym._checks import check_integer
from lftgym.envs.family import Family, LTIFamily, Member, make_family
from lftgym.envs.pairs import ErrorPair, PairSegment
from lftgym.envs.response import ResponseView
from lftgym.errors import ConfigError

__all__ = ["FamilyEnv", "LTIStack", "stacked_env"]


class FamilyEnv(gym.Env[np.ndarray, np.ndarray]):
    """Episodes on fresh members of a family, observed through their response so far.

    ## Description

    Each ``reset`` draws a member from ``self.np_random`` and starts a run of its
    :class:`~lftgym.envs.response.ResponseView`; one episode is one simulation of that member.

    ## Action Space

    The members' (the same for all): their next segment's control points in [-1, 1].

    ## Observation Space

    The response features and the time fraction (:mod:`lftgym.envs.response`).

    ## Rewards

    The member's rewards (increments of its ratio, summing to its objective), divided by the
    member's exact answer where the family has one (``scale_rewards``).

    ## Episode End

    As the member's env. The final info adds ``reference`` (the exact answer or None),
    ``fraction`` (objective / reference or None) and ``member`` (its kind and parameters).

    ## Arguments

    - ``family``: a :class:`~lftgym.envs.family.Family` or a :func:`make_family` spec.
    - ``window`` (default: the family's ``n_segments``, the whole run): segments of history observed.
    - ``scale_rewards`` (True): divide rewards by the exact answer where there is one.
    """

    metadata = {"render_modes": []}

    def __init__(self, *, family: Family | str = "lti", window: int | None = None,
                 scale_rewards: bool = True) -> None:
        self.family = make_family(family)
        self.window = check_integer(self.family.n_segments if window is None else window, "window", low=1)
        self.scale_rewards = bool(scale_rewards)
        probe = ResponseView.of(self.family.env(self.family.draw(np.random.default_rng(0))), self.window)
        self.action_space, self.observation_space = probe.action_space, probe.observation_space
        self.view: ResponseView | None = None
        #: the current member's own ErrorGain env (the view's simulation, its own observation)
        self.member_env = None
        self._scale, self._member, self._reference = 1.0, None, None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        member = self.family.draw(self.np_random)
        env = self.family.env(member)
        view = ResponseView.of(env, self.window)
        if view.observation_space.shape != self.observation_space.shape or \
                view.action_space.shape != self.action_space.shape:
            raise ConfigError(f"member {member.kind} {member.parameters} has observation shape "
                              f"{view.observation_space.shape} and action shape {view.action_space.shape}; "
                              f"the family's are {self.observation_space.shape} and {self.action_space.shape}")
        self.view, self.member_env, self._member = view, env, member
        self._reference = self.family.reference(env)
        self._scale = 1.0 / self._reference if self.scale_rewards and self._reference else 1.0
        return view.reset()

    def step(self, action):
        if self.view is None:
            raise ConfigError("call reset() before step()")
        obs, reward, terminated, truncated, info = self.view.step(action)
        if terminated:
            ref = self._reference
            info.update(reference=ref, fraction=None if not ref else info["objective"] / ref,
                        member={"kind": self._member.kind, "parameters": self._member.parameters})
        return obs, reward * self._scale, terminated, truncated, info


class LTIStack(ErrorPair):
    """Rows of different members of an :class:`~lftgym.envs.family.LTIFamily`, simulated as one batch.

    ``initial(batch)`` draws ``batch`` members from ``rng``; each row's error system
    ``x(k+1) = A x + B d``, ``delta y = (C x + D d) / g`` (``g``: the member's exact gain over the
    family's parametrisation, :meth:`exact_gains`) is carried in the row's state, so rows that
    restart draw new members.

    Parameters
    ----------
    family : LTIFamily
    seed : int, optional
        Seed of the member stream (:meth:`reseed` replaces it).
    divergence_bound : float
        A row whose state exceeds this magnitude is flagged as diverged.
    """

    def __init__(self, family: LTIFamily, *, seed: int | None = None, divergence_bound: float = 1e8) -> None:
        if not isinstance(family, LTIFamily):
            raise ConfigError(f"LTIStack needs an LTIFamily, got {type(family).__name__}")
        self.family = family
        probe = family.draw(np.random.default_rng(0)).pair
        self.signal_names, self.default_bounds, self.dt = probe.signal_names, probe.default_bounds, probe.dt
        self.obs_dim = probe.A.shape[0]
        self.divergence_bound = float(divergence_bound)
        self.reseed(seed)
        self._basis = family.env(Member(probe, "lti")).signal_history(
            np.eye(family.n_segments * family.inputs))                 # (P, N, nu): columns of L

    def reseed(self, seed: int | None) -> None:
        """Restart the member stream from ``seed``."""
        self.rng = np.random.default_rng(seed)

    def members(self, batch: int) -> dict[str, np.ndarray]:
        """``batch`` new members: their error systems' stacked ``A, B, C, D`` (the block-diagonal
        reference-minus-model system of :class:`~lftgym.envs.pairs.LTIPair`) and exact gains ``g``."""
        mats: dict[str, list] = {"A": [], "B": [], "C": [], "D": []}
        for _ in range(batch):
            (Ar, Br, Cr, Dr), (Am, Bm, Cm, Dm), _ = self.family.systems(self.rng)
            mats["A"].append(block_diag(Ar, Am))
            mats["B"].append(np.vstack([Br, Bm]))
            mats["C"].append(np.hstack([Cr, -Cm]))
            mats["D"].append(Dr - Dm)
        out = {k: np.stack(v) for k, v in mats.items()}
        out["g"] = self.exact_gains(out)
        return out

    def exact_gains(self, mats: dict[str, np.ndarray]) -> np.ndarray:
        """The exact gain of each stacked member (the largest generalised eigenvalue of
        ``(F^T F, L^T L)`` with ``F`` the error responses to the parametrisation's columns ``L``,
        as :func:`lftgym.envs.exact_gain` computes it for one pair), by one batched simulation."""
        b, P = mats["A"].shape[0], self._basis.shape[0]
        rows = {k: np.repeat(v, P, axis=0) for k, v in mats.items() if k != "g"}
        state = {"x": np.zeros((b * P, self.obs_dim)), **rows, "g": np.ones(b * P)}
        _, seg = self.advance(state, np.tile(self._basis, (b, 1, 1)), 0, None)
        F = seg.dy.reshape(b, P, -1)
        L = self._basis.reshape(P, -1)
        s, U = np.linalg.eigh(L @ L.T)
        W = U[:, s > s.max() * 1e-12] / np.sqrt(s[s > s.max() * 1e-12])
        FW = F.transpose(0, 2, 1) @ W                               # (b, N ny, rank)
        H = FW.transpose(0, 2, 1) @ FW
        return np.sqrt(np.maximum(np.linalg.eigvalsh(H)[:, -1], 0.0))

    def initial(self, batch):
        mats = self.members(batch)
        return {"x": np.zeros((batch, self.obs_dim)), **mats}

    def advance(self, state, signals, start, noise):
        x, A, C, g = state["x"], state["A"], state["C"], state["g"][:, None]
        bd = signals @ state["B"].transpose(0, 2, 1)
        dd = signals @ state["D"].transpose(0, 2, 1)
        dy = np.empty(signals.shape[:2] + (C.shape[1],))
        peak = np.zeros(x.shape[0])
        x = x[:, :, None]
        for k in range(signals.shape[1]):
            dy[:, k] = ((C @ x)[:, :, 0] + dd[:, k]) / g
            x = A @ x + bd[:, k, :, None]
            peak = np.maximum(peak, np.max(np.abs(x[:, :, 0]), axis=1))
        x = x[:, :, 0]
        diverged = ~(peak <= self.divergence_bound)
        return {**state, "x": x}, PairSegment(dy, signals, diverged, np.zeros(x.shape[0], dtype=bool))

    def observe(self, state):
        return state["x"]


def stacked_env(family: LTIFamily | str, *, window: int | None = None, seed: int | None = None) -> ResponseView:
    """The LTI family as one batched falsification env: each row of a rollout is its own member
    (:class:`LTIStack`), observed through its response; its objective is the fraction of the
    member's exact gain."""
    family = make_family(family)
    return ResponseView(pair=LTIStack(family, seed=seed), window=window, n_outputs=family.outputs,
                        n_segments=family.n_segments, segment_steps=family.segment_steps)
