"""The agent interface, the falsification result and budget accounting shared by every agent.

Every agent maximises the objective of a falsification environment (the ratio
``||dy|| / ||d||`` of the paper's Section V-A for ``ErrorGain``, eq. (14)) by spending simulations.
The budget is enforced by :class:`CountingEvaluator`: every simulation of a run, black-box
evaluation or RL episode alike, goes through one counter that refuses to go beyond the budget.
"""

from __future__ import annotations

import json
import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents._checks import check_budget, check_int, check_memory, check_seed, evaluations_bytes
from lftgym.envs.base import check_batch
from lftgym.errors import ConfigError, LftgymError

__all__ = ["Agent", "BudgetExceeded", "CountingEvaluator", "Evaluation", "FalsificationResult",
           "check_budget", "check_int", "env_dims", "jsonable"]

PHASES = ("search", "training")


class BudgetExceeded(LftgymError, RuntimeError):
    """An agent asked for more simulations than its budget allows."""


def jsonable(value, *, infinity: float | str = 1e308):
    """Convert numpy scalars and arrays (also nested in dicts and lists) to plain JSON types.

    NaN becomes None and +-inf becomes +-``infinity``: a large number (the default, so that a
    result reloads as floats) or, with ``infinity="inf"``, the strings "inf" and "-inf" (for
    reports people read). Other objects become their ``repr``.
    """
    if isinstance(value, dict):
        return {str(k): jsonable(v, infinity=infinity) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, infinity=infinity) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), infinity=infinity)
    if isinstance(value, np.generic):
        return jsonable(value.item(), infinity=infinity)
    if isinstance(value, float) and not np.isfinite(value):
        if np.isnan(value):
            return None
        if isinstance(infinity, str):
            return infinity if value > 0 else "-" + infinity
        return infinity if value > 0 else -infinity
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return repr(value)  # e.g. a storage object among an agent's settings


@dataclass
class Evaluation:
    """One simulation: its parameters, objective, wall time (s), final info and phase."""

    params: list[float]
    objective: float
    wall_time: float
    info: dict[str, Any] = field(default_factory=dict)
    phase: str = "search"


@dataclass
class FalsificationResult:
    """Everything a run of an agent produced, enough to replay its best simulation exactly.

    Attributes
    ----------
    agent : str
        Registered name of the agent.
    seed : int or None
        The seed of the run; the same agent, settings, env and seed replay the same result.
    budget : int
        The simulation budget of the run.
    evaluations : list of Evaluation
        Every simulation in the order it was run (training episodes of RL agents included).
    settings : dict
        The agent's settings.
    extras : dict
        Agent-specific outcomes (e.g. best robustness and falsification index of S-TaLiRo agents).
    """

    agent: str
    seed: int | None
    budget: int
    evaluations: list[Evaluation] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def n_simulations(self) -> int:
        """Number of simulations spent (never more than ``budget``)."""
        return len(self.evaluations)

    @property
    def n_training_simulations(self) -> int:
        """Simulations spent training (RL agents), zero for the black-box agents."""
        return sum(e.phase == "training" for e in self.evaluations)

    @property
    def n_search_simulations(self) -> int:
        """Simulations spent searching (every simulation that is not training)."""
        return self.n_simulations - self.n_training_simulations

    @property
    def objectives(self) -> np.ndarray:
        """Objective of each simulation, in order."""
        return np.array([e.objective for e in self.evaluations], dtype=float)

    @property
    def curve(self) -> np.ndarray:
        """Best objective so far after each simulation, shape ``(n_simulations,)``."""
        obj = self.objectives
        return np.maximum.accumulate(obj) if obj.size else obj

    @property
    def best_index(self) -> int:
        """Index (0-based) of the first simulation that reached the best objective."""
        if not self.evaluations:
            raise ConfigError("the result holds no evaluation; run the agent with a budget >= 1")
        return int(np.argmax(self.objectives))

    @property
    def best_objective(self) -> float:
        """Largest objective found."""
        return float(self.evaluations[self.best_index].objective)

    @property
    def best_params(self) -> np.ndarray:
        """Parameters (in [-1, 1]) of the best simulation: ``env.unwrapped.evaluate`` replays it."""
        return np.array(self.evaluations[self.best_index].params, dtype=float)

    def curve_at(self, budget: int) -> np.ndarray:
        """The curve padded with its last value (or cut) to length ``budget``."""
        c = self.curve
        if c.size >= budget:
            return c[:budget]
        return np.concatenate([c, np.full(budget - c.size, c[-1] if c.size else np.nan)])

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (numpy converted); :meth:`from_dict` inverts it."""
        return jsonable(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FalsificationResult:
        """Rebuild a result written by :meth:`to_dict`."""
        evals = [Evaluation(**e) for e in data.get("evaluations", [])]
        return cls(agent=data["agent"], seed=data["seed"], budget=data["budget"], evaluations=evals,
                   settings=data.get("settings", {}), extras=data.get("extras", {}))

    def save(self, path) -> Path:
        """Write the result as JSON to ``path`` and return the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict()))
        return path

    @classmethod
    def load(cls, path) -> FalsificationResult:
        """Read a result written by :meth:`save`."""
        return cls.from_dict(json.loads(Path(path).read_text()))

    def summary(self) -> str:
        """One line: agent, seed, simulations and best objective."""
        return (f"{self.agent} seed={self.seed}: best {self.best_objective:.6g} after "
                f"{self.n_simulations}/{self.budget} simulations "
                f"({self.n_training_simulations} training)")


def env_dims(env) -> tuple[int, int, int]:
    """``(param_dim, n_segments, action_dim)`` of a falsification env, checked for consistency."""
    base = getattr(env, "unwrapped", env)
    try:
        dims = int(base.param_dim), int(base.n_segments), int(base.action_dim)
    except AttributeError as exc:
        raise ConfigError(f"{type(base).__name__} is not a falsification env: it lacks {exc.name!r}; "
                          "agents need param_dim, n_segments, action_dim and evaluate()") from exc
    if not 1 <= dims[0] <= dims[1] * dims[2]:
        raise ConfigError(f"param_dim {dims[0]} must lie in [1, n_segments {dims[1]} x action_dim {dims[2]}] "
                          "(run constants appear once in the parameter vector)")
    return dims


class CountingEvaluator:
    """Evaluates parameters through ``env.unwrapped.evaluate`` and records every simulation.

    It is the single gate to the simulator during a run: :meth:`evaluate` and :meth:`record` refuse
    (raise :class:`BudgetExceeded`) anything beyond ``budget`` simulations, so no agent can
    overspend. Objectives are evaluated with the env's fixed noise seed (``seed=None``), so every
    agent faces the same deterministic objective.

    Parameters
    ----------
    env : gymnasium.Env
        A falsification env (contract: ``evaluate``, ``param_dim``).
    result : FalsificationResult
        The result that receives every evaluation.
    """

    def __init__(self, env, result: FalsificationResult) -> None:
        self.env = env
        self.base = getattr(env, "unwrapped", env)
        self.param_dim = env_dims(env)[0]
        self.result = result
        self.budget = check_budget(result.budget)
        self._reserved = 0

    @property
    def used(self) -> int:
        """Simulations spent or reserved so far."""
        return self.result.n_simulations + self._reserved

    @property
    def remaining(self) -> int:
        """Simulations still allowed."""
        return self.budget - self.used

    def reserve(self, n: int = 1) -> None:
        """Claim ``n`` simulations before running them (raises :class:`BudgetExceeded` if over)."""
        if n > self.remaining:
            raise BudgetExceeded(f"{n} more simulation(s) would exceed the budget of {self.budget} "
                                 f"({self.used} already spent); ask for at most {self.remaining}")
        self._reserved += n

    def record(self, params, objective: float, wall_time: float, info: dict | None = None, *,
               phase: str = "search") -> None:
        """Record one simulation run outside :meth:`evaluate` (an RL episode) after :meth:`reserve`."""
        if phase not in PHASES:
            raise ConfigError(f"phase must be one of {PHASES}, got {phase!r}")
        if self._reserved < 1:
            self.reserve(1)
        self._reserved -= 1
        self.result.evaluations.append(Evaluation(
            params=[float(p) for p in np.asarray(params, dtype=float).ravel()],
            objective=float(objective), wall_time=float(wall_time),
            info=jsonable(info or {}), phase=phase))

    def evaluate(self, params, *, phase: str = "search", with_info: bool = False):
        """Evaluate a batch ``(n, param_dim)`` in one call to the env; return the objectives.

        With ``with_info=True`` return ``(objectives, infos)``. Parameters are clipped to [-1, 1].
        """
        params = np.clip(check_batch(params, "params", self.param_dim), -1.0, 1.0)
        n = params.shape[0]
        self.reserve(n)
        start = time.perf_counter()
        try:
            obj, infos = self.base.evaluate(params, return_info=True)
        except BaseException:
            self._reserved -= n
            raise
        wall = (time.perf_counter() - start) / n
        obj = np.asarray(obj, dtype=float).reshape(n)
        for p, o, info in zip(params, obj, infos):
            self.record(p, o, wall, _strip_params(info), phase=phase)
        return (obj, list(infos)) if with_info else obj


def _strip_params(info: dict) -> dict:
    """The info to store: without ``params`` (stored as the evaluation's parameters) and without
    the per-sample arrays ``samples`` / ``signals`` (large; replay the parameters to get them)."""
    return {k: v for k, v in info.items() if k not in ("params", "samples", "signals")}


class Agent(ABC):
    """A search agent: ``run(env, budget, seed)`` maximises the env's objective.

    Subclasses set ``name`` and implement :meth:`_search`, which spends simulations only through
    the :class:`CountingEvaluator` it is given; :meth:`run` builds the result and checks inputs.
    """

    name: str = "agent"

    def settings(self) -> dict[str, Any]:
        """The constructor settings (public attributes not ending in ``_``)."""
        return {k: jsonable(v) for k, v in vars(self).items()
                if not k.startswith("_") and not k.endswith("_")}

    def run(self, env, budget: int, seed: int | None = None) -> FalsificationResult:
        """Search ``env`` with at most ``budget`` simulations and return the result.

        Parameters
        ----------
        env : gymnasium.Env
            A falsification env following the contract of ``lftgym.envs``.
        budget : int
            Maximum number of simulations (>= 1), training included.
        seed : int, optional
            Seed of the agent's randomness (an integer >= 0); the same seed replays the same
            result.

        Raises
        ------
        ConfigError
            Before any simulation, for a budget or seed that is not an integer >= 1 (>= 0), or a
            run that would not fit in the machine's free memory (:meth:`check_run`).
        """
        budget = check_budget(budget)
        seed = check_seed(seed)
        result = FalsificationResult(agent=self.name, seed=seed, budget=budget,
                                     settings=self.settings())
        evaluator = CountingEvaluator(env, result)
        self.check_run(evaluator.param_dim, budget)
        self._search(env, evaluator, seed)
        return result

    def memory_bytes(self, param_dim: int, budget: int) -> int:
        """Estimated peak memory of a run (bytes): its stored simulations, for most agents."""
        return evaluations_bytes(budget, param_dim)

    def check_run(self, param_dim: int, budget: int, processes: int = 1) -> None:
        """Refuse, before anything runs, a run that cannot complete on this machine.

        Parameters
        ----------
        param_dim, budget : int
            The env's parameters and the simulations of one run.
        processes : int
            Runs side by side (``lftgym workers``), each needing :meth:`memory_bytes`.

        Raises
        ------
        ConfigError
            If the runs need more memory than is free.
        """
        check_memory(self.memory_bytes(param_dim, budget), f"a budget of {budget} simulations",
                     "lower the budget", processes)

    @abstractmethod
    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        """Spend the evaluator's budget; put agent-specific outcomes in ``evaluator.result.extras``."""
