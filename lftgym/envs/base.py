"""The shared machinery of the falsification environments (the falsification-environment contract).

One episode is one simulation of ``n_segments * segment_steps`` samples, split into
``n_segments`` decision steps. An action in [-1, 1]^action_dim sets the next segment's control
points of the searched signals (:mod:`lftgym.envs.signals`). The objective of a run is a function
of running sums accumulated over the samples (e.g. ``sum ||delta y||^2`` and ``sum ||d||^2``);
the reward of a step is the increase of the objective evaluated on the sums so far, so the rewards
of an episode telescope to its objective. A black-box search calls :meth:`FalsificationEnv.evaluate`
with a batch of flat parameter vectors; it runs the very same segment code over the whole batch
at once, so an episode stepped with actions ``a_0 .. a_{K-1}`` and ``evaluate(concat(a))`` agree.

Subclasses implement the simulation through five hooks: ``_draw_noise`` (the randomness that is
not searched, drawn once per run and shared by every row of a batch: common random numbers),
``_initial`` (the batched initial simulation state), ``_advance`` (simulate one segment for every
row), ``_objective`` (objective and its parts from the running sums) and ``_observe_state``
(normalised current state of the simulated system(s)).

Validity (the envelope as a constraint): a subclass may mark, per sample, where a run stops being
a valid witness (it left the envelope H, its model's scheduling left the bounds the IQC analysis
is given, or it diverged): ``SegmentResult.ended`` and ``reason``. The run then counts only up to
the last valid sample (the subclass's sums cover those samples only) and its episode ends there,
with ``info["invalid"]`` naming the reason. This keeps the objective informative near the edge of
H and keeps every objective a valid lower bound: by causality the prefix of a run is the response
to the truncated input, which is a trajectory inside H.

Parameters: the flat parameter vector of :meth:`FalsificationEnv.evaluate` holds the live entries
of the actions only: a run constant (:class:`lftgym.envs.signals.Signal`) appears once (the first
control point of the first action), so no parameter is without effect. An action (``step``) still
has the full ``action_dim`` entries; those of run constants after the first are ignored.

Divergence: a row whose segment produced a non-finite value, or that the subclass flags as
diverged, keeps the objective it had after its last finite segment (that is the documented value
of a diverged run), its state is replaced by a fresh initial state so that no NaN spreads, and its
episode ends with ``info["diverged"] = True``. ``step`` and ``evaluate`` never raise for that and
never return NaN. ``info["params"]`` holds the actions of the segments that were simulated
(including the one that diverged) and zeros after it, so ``evaluate`` of it replays the run.

Randomness: the unsearched noise comes from ``numpy.random.default_rng(noise_seed)`` (the
contract's common random numbers), not from ``self.np_random``: ``reset(seed=s)`` seeds both and
sets ``noise_seed = s``, so an episode stepped after ``reset(seed=s)`` and ``evaluate(p, seed=s)``
see the same noise, and without a seed every episode sees the same noise (a deterministic
objective of the searched parameters).
"""

from __future__ import annotations

import dataclasses
import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lftgym._checks import check_integer, check_keywords, check_seed
from lftgym.envs.signals import SignalSet
from lftgym.errors import ConfigError, ShapeError

OBS_CLIP = 10.0


@dataclass
class SegmentResult:
    """What a subclass's ``_advance`` returns for one segment of every row.

    Attributes
    ----------
    sums : dict of str to array (batch,)
        Increments of the running sums the objective is computed from.
    diverged : array of bool (batch,)
        Rows that diverged or left the integrator's range in this segment.
    left_envelope : array of bool (batch,)
        Rows whose trajectory left the envelope in this segment (information only).
    samples : dict of str to array (batch, steps, k), optional
        Per-sample data to hand back in ``info["samples"]`` (rows of ``keep`` only).
    keep : array of bool (batch, steps), optional
        Which samples to keep.
    ended : array of bool (batch,), optional
        Rows whose run stopped being a valid witness in this segment; their ``sums`` cover the
        valid samples only and their episode ends here (see the module docstring).
    reason : array of str (batch,), optional
        Why each ended row ended (e.g. ``"left_envelope"``, ``"scheduling"``, ``"diverged"``).
    """

    sums: dict[str, np.ndarray]
    diverged: np.ndarray
    left_envelope: np.ndarray
    samples: dict[str, np.ndarray] | None = None
    keep: np.ndarray | None = None
    ended: np.ndarray | None = None
    reason: np.ndarray | None = None


def _tree_map(fn, tree: Any, *others: Any) -> Any:
    """Apply ``fn(leaf, *other_leaves)`` to the array leaves of a tree (other leaves from ``tree``).

    Trees are arrays, dicts, tuples, lists and dataclasses; non-array leaves are kept as they are.
    """
    if isinstance(tree, np.ndarray):
        return fn(tree, *others)
    if isinstance(tree, dict):
        return {k: _tree_map(fn, v, *(o[k] for o in others)) for k, v in tree.items()}
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        return dataclasses.replace(tree, **{
            f.name: _tree_map(fn, getattr(tree, f.name), *(getattr(o, f.name) for o in others))
            for f in dataclasses.fields(tree) if f.init})
    if isinstance(tree, (tuple, list)):
        items = [_tree_map(fn, v, *(o[i] for o in others)) for i, v in enumerate(tree)]
        return type(tree)(*items) if hasattr(tree, "_fields") else type(tree)(items)
    return tree


def tree_take(tree: Any, rows: np.ndarray, batch: int) -> Any:
    """The rows ``rows`` (indices) of every batched array (leading axis ``batch``) of a tree."""
    return _tree_map(lambda a: a[rows] if a.ndim and a.shape[0] == batch else a, tree)


def tree_put(tree: Any, rows: np.ndarray, sub: Any, batch: int) -> Any:
    """A copy of ``tree`` whose batched arrays have ``sub``'s values at ``rows``."""
    def put(a, b):
        if not (a.ndim and a.shape[0] == batch):
            return a
        out = a.copy()
        out[rows] = b
        return out
    return _tree_map(put, tree, sub)


@dataclass
class Rollout:
    """A batch of runs in progress, each row at its own segment (see the module docstring)."""

    env: FalsificationEnv
    batch: int
    noise: Any
    collect: bool = False
    state: Any = field(init=False)
    segment: np.ndarray = field(init=False)
    sums: dict[str, np.ndarray] = field(init=False)
    objective: np.ndarray = field(init=False)
    parts: dict[str, np.ndarray] = field(init=False)
    previous: np.ndarray = field(init=False)
    first: np.ndarray = field(init=False)
    params: np.ndarray = field(init=False)
    diverged: np.ndarray = field(init=False)
    left_envelope: np.ndarray = field(init=False)
    ended: np.ndarray = field(init=False)
    reason: list = field(init=False)
    samples: list = field(init=False)

    def __post_init__(self) -> None:
        self.segment = np.zeros(self.batch, dtype=int)
        self.sums, self.parts = {}, {}
        self.objective = np.zeros(self.batch)
        self.previous = np.zeros((self.batch, self.env.signals.n_signals))
        self.first = np.zeros((self.batch, self.env.signals.n_signals))
        self.params = np.zeros((self.batch, self.env.n_segments * self.env.action_dim))   # the actions
        self.diverged = np.zeros(self.batch, dtype=bool)
        self.left_envelope = np.zeros(self.batch, dtype=bool)
        self.ended = np.zeros(self.batch, dtype=bool)
        self.reason = [None] * self.batch
        self.samples = [[] for _ in range(self.batch)]
        self.state = self.env._initial(self.batch)

    @property
    def done(self) -> np.ndarray:
        """Rows whose run is over (all segments simulated, diverged, or ended as invalid)."""
        return (self.segment >= self.env.n_segments) | self.diverged | self.ended

    def reset_rows(self, rows: np.ndarray) -> None:
        """Start the runs of ``rows`` (a boolean mask) afresh."""
        if not rows.any():
            return
        idx = np.flatnonzero(rows)
        self.state = tree_put(self.state, idx, self.env._initial(idx.size), self.batch)
        self.segment[rows] = 0
        for arr in (self.objective, *self.sums.values(), *self.parts.values(), self.params):
            arr[rows] = 0.0
        self.diverged[rows] = False
        self.left_envelope[rows] = False
        self.ended[rows] = False
        for i in np.flatnonzero(rows):
            self.samples[i] = []
            self.reason[i] = None

    def advance(self, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Simulate the next segment of the ``active`` rows; returns their rewards (0 elsewhere).

        Rows are grouped by their segment index (normally all rows are at the same one) and each
        group is simulated as one batch.
        """
        env = self.env
        active = ~self.done if active is None else active & ~self.done
        actions = np.clip(check_batch(actions, "actions", env.action_dim, rows=self.batch), -1.0, 1.0)
        rewards = np.zeros(self.batch)
        for k in np.unique(self.segment[active]):
            rows = np.flatnonzero(active & (self.segment == k))
            rewards[rows] = self._advance_rows(rows, int(k), actions[rows])
        return rewards

    def _advance_rows(self, rows: np.ndarray, k: int, actions: np.ndarray) -> np.ndarray:
        env, n = self.env, rows.size
        if k == 0:
            values, first, last = env.signals.segment_from_actions(actions)
            self.first[rows] = first
        else:
            values, _, last = env.signals.segment_from_actions(actions, self.first[rows], self.previous[rows])
        whole = n == self.batch
        state = self.state if whole else tree_take(self.state, rows, self.batch)
        with np.errstate(all="ignore"):
            state, result = env._advance(state, values, k, self.noise)
            finite = np.ones(n, dtype=bool)
            for inc in result.sums.values():
                finite &= np.isfinite(inc)
            bad = np.asarray(result.diverged, dtype=bool) | ~finite
            ok = ~bad
            sums = {}
            for key, inc in result.sums.items():
                self.sums.setdefault(key, np.zeros(self.batch))
                sums[key] = self.sums[key][rows] + np.where(ok, inc, 0.0)
                self.sums[key][rows] = sums[key]
            objective, parts = env._objective(sums)
        objective = np.where(ok, np.nan_to_num(objective, nan=0.0, posinf=0.0), self.objective[rows])
        rewards = objective - self.objective[rows]
        self.objective[rows] = objective
        for key, value in parts.items():
            self.parts.setdefault(key, np.zeros(self.batch))
            self.parts[key][rows] = np.where(ok, value, self.parts[key][rows])
        self.params[rows, k * env.action_dim:(k + 1) * env.action_dim] = actions
        self.left_envelope[rows] |= ok & np.asarray(result.left_envelope, dtype=bool)
        self.diverged[rows] = bad
        if result.ended is not None:
            ended = ok & np.asarray(result.ended, dtype=bool)
            self.ended[rows] = ended
            for j in np.flatnonzero(ended):
                self.reason[rows[j]] = str(result.reason[j])
        for j in np.flatnonzero(bad):
            self.reason[rows[j]] = "diverged"
        if self.collect and result.samples is not None:
            keep = result.keep & ok[:, None]       # a diverged segment hands back no samples
            for j in range(n):
                self.samples[rows[j]].append({key: v[j][keep[j]] for key, v in result.samples.items()})
        self.previous[rows] = last
        if bad.any():       # a diverged row restarts from a clean state, so that no NaN spreads
            state = tree_put(state, np.flatnonzero(bad), env._initial(int(bad.sum())), n)
        self.state = state if whole else tree_put(self.state, rows, state, self.batch)
        self.segment[rows] += 1
        return rewards

    def observation(self) -> np.ndarray:
        """Observations of every row, float32, clipped to the observation space."""
        env = self.env
        with np.errstate(all="ignore"):
            state_obs = np.asarray(env._observe_state(self.state), dtype=float)
            norms = np.asarray(env._norm_features(self.sums, self.batch), dtype=float)
        time = (self.segment / env.n_segments)[:, None]
        obs = np.concatenate([np.clip(state_obs, -OBS_CLIP, OBS_CLIP), time,
                              np.clip(norms, 0.0, OBS_CLIP)], axis=1)
        return np.nan_to_num(obs, nan=0.0).astype(np.float32)

    def info(self, row: int, final: bool) -> dict:
        """The info dict of one row; the final one carries the objective, its parts and params."""
        info = {"segment": int(self.segment[row]), "diverged": bool(self.diverged[row]),
                "left_envelope": bool(self.left_envelope[row]), "invalid": self.reason[row]}
        if final:
            info["objective"] = float(self.objective[row])
            info.update({k: float(v[row]) for k, v in self.parts.items()})
            info["params"] = self.params[row, self.env.live].copy()
            if self.collect:
                info["samples"] = _concat_samples(self.samples[row])
        return info


def check_batch(values, name: str, width: int, *, rows: int | None = None) -> np.ndarray:
    """``values`` as a float array (batch, width), or the project's ShapeError saying what is wrong.

    Accepts one vector ``(width,)`` (a batch of one). Rejects other shapes (no silent reshape),
    complex, boolean or non-numeric entries, NaN or inf, and empty batches.
    """
    arr = np.asarray(values)
    if arr.dtype.kind not in "iuf":
        raise ShapeError(f"{name} must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width or (rows is not None and arr.shape[0] != rows):
        want = f"({width},)" if rows == 1 else f"({'batch' if rows is None else rows}, {width})"
        raise ShapeError(f"{name} must have shape {want}, got {np.shape(values)}")
    if arr.shape[0] == 0:
        raise ShapeError(f"{name} is an empty batch; pass at least one row")
    if not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name}: NaN or inf entries; pass finite values in [-1, 1]")
    return arr


def _concat_samples(chunks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not chunks:
        return {}
    return {k: np.concatenate([c[k] for c in chunks], axis=0) for k in chunks[0]}


class FalsificationEnv(gym.Env[np.ndarray, np.ndarray], ABC):
    """Base class of the falsification environments (see the module docstring for the contract).

    Parameters
    ----------
    signals : SignalSet
        The searched signals and their parametrisation.
    n_segments : int
        Decision steps per episode.
    obs_state_dim : int
        Size of the normalised-state part of the observation.
    n_norms : int
        Number of running-norm features in the observation.
    noise_seed : int or None
        Seed of the randomness that is not searched; ``reset(seed=s)`` replaces it by ``s``.
    collect_samples : bool
        Whether the final info (of an episode, or of ``evaluate(..., return_info=True)``) carries
        ``"samples"``: the per-sample data the subclass hands back (e.g. in-envelope samples).
    """

    metadata = {"render_modes": []}

    def __init_subclass__(cls, **kwargs) -> None:
        """Each subclass's constructor refuses unknown keywords with a :class:`ConfigError` that
        lists the accepted ones (``gym.make`` passes its keywords straight through)."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return

        @functools.wraps(init)
        def checked(self, *args, **kw) -> None:
            check_keywords(init, kw, f"{cls.__name__} (lftgym.envs)")
            init(self, *args, **kw)

        cls.__init__ = checked

    def __init__(self, *, signals: SignalSet, n_segments: int, obs_state_dim: int, n_norms: int,
                 noise_seed: int | None = 0, collect_samples: bool = False) -> None:
        self.signals = signals
        self.n_segments = check_integer(n_segments, "n_segments", low=1)
        self.segment_steps = signals.segment_steps
        self.horizon = self.n_segments * self.segment_steps
        self.action_dim = signals.action_dim
        #: which entries of the concatenated actions are parameters (run constants appear once)
        self.live = signals.live_entries(self.n_segments)
        self.param_dim = int(self.live.sum())
        self.noise_seed = check_seed(noise_seed, "noise_seed")
        self.collect_samples = collect_samples
        self.action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        obs_dim = int(obs_state_dim) + 1 + int(n_norms)
        low = np.concatenate([np.full(obs_state_dim, -OBS_CLIP), np.zeros(1 + n_norms)])
        self.observation_space = spaces.Box(low.astype(np.float32), np.full(obs_dim, OBS_CLIP, np.float32),
                                            (obs_dim,), np.float32)
        self._rollout: Rollout | None = None

    # ---- hooks ----------------------------------------------------------------------------
    @abstractmethod
    def _draw_noise(self, rng: np.random.Generator) -> Any:
        """The unsearched randomness of one run over the whole horizon, common to every row."""

    @abstractmethod
    def _initial(self, batch: int) -> Any:
        """The initial simulation state of ``batch`` rows (a tree of arrays, leading axis = batch)."""

    @abstractmethod
    def _advance(self, state: Any, values: np.ndarray, segment: int,
                 noise: Any) -> tuple[Any, SegmentResult]:
        """Simulate segment ``segment`` of every row of ``state``; ``values`` (batch, steps, n_signals)."""

    @abstractmethod
    def _objective(self, sums: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The objective (batch,) and its named parts from the running sums."""

    @abstractmethod
    def _observe_state(self, state: Any) -> np.ndarray:
        """The normalised current state of the simulated system(s), shape (batch, obs_state_dim)."""

    @abstractmethod
    def _norm_features(self, sums: dict[str, np.ndarray], batch: int) -> np.ndarray:
        """Running-norm features for the observation, shape (batch, n_norms), non-negative."""

    # ---- black box ------------------------------------------------------------------------
    def rollout(self, batch: int, *, seed: int | None = None, collect: bool = False) -> Rollout:
        """A fresh batch of runs whose noise comes from ``default_rng(seed or noise_seed)``."""
        rng = np.random.default_rng(self.noise_seed if seed is None else check_seed(seed))
        return Rollout(self, check_integer(batch, "batch", low=1), self._draw_noise(rng), collect)

    def evaluate(self, params, *, seed: int | None = None, return_info: bool = False):
        """Objectives of a batch of flat parameter vectors, run open loop in one simulation.

        Parameters
        ----------
        params : array, shape (batch, param_dim) or (param_dim,)
            Row-major: segment 0's action first; entries in [-1, 1] (clipped).
        seed : int, optional
            Seed of the unsearched randomness (same for every row); default ``noise_seed``.
        return_info : bool
            Also return one final-info dict per row.

        Returns
        -------
        objectives : array (batch,), float64
        infos : list of dict (only with ``return_info``)
        """
        actions = self.actions(params)
        ro = self.rollout(actions.shape[0], seed=seed, collect=return_info and self.collect_samples)
        for k in range(self.n_segments):
            ro.advance(actions[:, k])
        objectives = ro.objective.astype(np.float64)
        if return_info:
            return objectives, [ro.info(i, True) for i in range(ro.batch)]
        return objectives

    def actions(self, params) -> np.ndarray:
        """The actions (batch, n_segments, action_dim) of flat parameter vectors (batch, param_dim).

        Entries that are not parameters (run constants after their first control point) are 0;
        the environment holds the constants at their first value.
        """
        p = check_batch(params, "params", self.param_dim)
        full = np.zeros((p.shape[0], self.n_segments * self.action_dim))
        full[:, self.live] = p
        return full.reshape(p.shape[0], self.n_segments, self.action_dim)

    def signal_history(self, params) -> np.ndarray:
        """The searched signals' samples over the horizon, shape (batch, horizon, n_signals)."""
        actions = np.clip(self.actions(params), -1.0, 1.0)
        chunks, first, previous = [], None, None
        for k in range(self.n_segments):
            values, first, previous = self.signals.segment_from_actions(actions[:, k], first, previous)
            chunks.append(values)
        return np.concatenate(chunks, axis=1)

    # ---- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=check_seed(seed))
        if seed is not None:
            self.noise_seed = int(seed)
        self._rollout = self.rollout(1, collect=self.collect_samples)
        return self._rollout.observation()[0], self._rollout.info(0, False)

    def step(self, action):
        if self._rollout is None:
            raise ConfigError("call reset() before step()")
        ro = self._rollout
        if bool(ro.done[0]):
            raise ConfigError("the episode is over; call reset() to start a new one")
        reward = float(ro.advance(check_batch(action, "action", self.action_dim, rows=1))[0])
        terminated = bool(ro.done[0])
        return ro.observation()[0], reward, terminated, False, ro.info(0, terminated)
