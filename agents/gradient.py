"""Gradient-based falsification: exact gradients through the simulator, with honest cost accounting.

:class:`GradientOracle` is the gate to the simulator for the structure-exploiting agents: a
forward run of one parameter vector counts as one simulation (one evaluation in the result, with
its objective); its adjoint counts as ``gradient_cost - 1`` more (recorded as evaluations of the
same parameters and objective with ``info["kind"] = "adjoint"``), where ``gradient_cost`` is the
pair's declared factor (:func:`lftgym.envs.gradients.gradient_cost`, measured by
``benchmarks/bench_gradients.py``). So ``n_simulations`` and the best-so-far curve of these agents
count the same unit as the black-box agents' and budgets compare fairly.

:class:`GradientAscent` (``agents.make("gradient")``): multistart projected gradient ascent on
the objective in the box ``[-1, 1]^param_dim``, by L-BFGS-B (SciPy, bounds as constraints) or
by Adam with projection (clipping) onto the box. Each start ends on the stopping rule of
:func:`converged` (the objective's relative change over its last ``window`` iterations at most
``tol``) or on its share of the budget; the result's extras say which (``converged``, ``stop``,
``simulations``, ``values``: each start's objective per iteration).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from agents.base import Agent, BudgetExceeded, CountingEvaluator, check_int
from lftgym.envs.gradients import (Trajectory, check_gradients, gradient_cost, objective_gradient,
                                   params_adjoint, simulate)
from lftgym.errors import ConfigError


class GradientOracle:
    """Forward runs, adjoints and gradients of an env, each charged to a :class:`CountingEvaluator`.

    Parameters
    ----------
    env : gymnasium.Env
        An env with exact gradients (else :class:`ConfigError`, nothing run).
    evaluator : CountingEvaluator
        Receives every simulation; refuses (``BudgetExceeded``) beyond the budget.
    """

    def __init__(self, env, evaluator: CountingEvaluator) -> None:
        self.env = check_gradients(env)
        self.evaluator = evaluator
        self.cost = gradient_cost(env)

    @property
    def gradients_left(self) -> int:
        """How many more gradient (forward + adjoint) evaluations the budget allows."""
        return self.evaluator.remaining // self.cost

    def simulate(self, params) -> Trajectory:
        """Forward runs of a batch (one simulation per row, recorded with its objective)."""
        p = np.clip(np.atleast_2d(np.asarray(params, dtype=float)), -1.0, 1.0)
        if p.shape[0] > self.evaluator.remaining:
            raise BudgetExceeded(f"{p.shape[0]} simulation(s) asked, {self.evaluator.remaining} are left")
        start = time.perf_counter()
        traj = simulate(self.env, p)
        wall = (time.perf_counter() - start) / p.shape[0]
        reason = traj.pair.reason
        for i in range(p.shape[0]):
            why = (str(reason[i]) or None) if reason is not None else None
            self.evaluator.record(p[i], traj.objective[i], wall, {
                "kind": "forward", "diverged": bool(traj.diverged[i]), "ended": bool(traj.ended[i]),
                "invalid": "diverged" if traj.diverged[i] else why,
                "left_envelope": bool(traj.pair.left_envelope[i]),
                "error_norm": float(np.sqrt(traj.error_sq[i])),
                "input_norm": float(np.sqrt(traj.input_sq[i]))})
        return traj

    def _charge_adjoint(self, traj: Trajectory, wall: float) -> None:
        n = traj.params.shape[0]
        for i in range(n):
            for _ in range(self.cost - 1):
                self.evaluator.record(traj.params[i], traj.objective[i], wall / n / (self.cost - 1),
                                      {"kind": "adjoint"})

    def _adjoint(self, traj: Trajectory, compute):
        n = traj.params.shape[0]
        if n * (self.cost - 1) > self.evaluator.remaining:
            raise BudgetExceeded(f"an adjoint of {n} row(s) costs {n * (self.cost - 1)} simulations, "
                                 f"{self.evaluator.remaining} are left")
        start = time.perf_counter()
        out = compute()
        self._charge_adjoint(traj, time.perf_counter() - start)
        return out

    def adjoint(self, traj: Trajectory, cot_dy: np.ndarray) -> np.ndarray:
        """``P'^T G'^T cot_dy`` (batch, param_dim) along a simulated batch (charged as adjoints)."""
        return self._adjoint(traj, lambda: params_adjoint(self.env, traj, cot_dy))

    def gradient(self, traj: Trajectory) -> np.ndarray:
        """The objective's gradient at a simulated batch (charged as adjoints)."""
        return self._adjoint(traj, lambda: objective_gradient(self.env, traj))

    def value_and_gradient(self, params) -> tuple[np.ndarray, np.ndarray]:
        """Objectives and gradients of a batch: ``cost`` simulations per row."""
        p = np.atleast_2d(np.asarray(params, dtype=float))
        if p.shape[0] * self.cost > self.evaluator.remaining:
            raise BudgetExceeded(f"{p.shape[0]} gradient(s) cost {p.shape[0] * self.cost} simulations, "
                                 f"{self.evaluator.remaining} are left")
        traj = self.simulate(p)
        return traj.objective, self.gradient(traj)


def converged(values: list[float], tol: float, window: int) -> bool:
    """The stopping rule of the power and gradient searches: the last ``window + 1`` objective
    values lie within ``tol`` of the last one, relative (``max - min <= tol |J|``)."""
    if len(values) <= window:
        return False
    last = values[-window - 1:]
    return bool(max(last) - min(last) <= tol * abs(last[-1]))


def start_points(rng: np.random.Generator, dim: int, n: int, x0=None) -> np.ndarray:
    """``n`` start points in the box: ``x0`` first when given, the others uniform at random."""
    starts = rng.uniform(-1.0, 1.0, (n, dim))
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.size != dim:
            raise ConfigError(f"x0 has {x0.size} entries, the env has {dim} parameters")
        starts[0] = np.clip(x0, -1.0, 1.0)
    return starts


class GradientAscent(Agent):
    """Multistart projected gradient ascent with exact gradients (``agents.make("gradient")``).

    Parameters
    ----------
    method : {"lbfgsb", "adam"}
        L-BFGS-B (SciPy) with the box as bounds, or Adam whose iterates are clipped to the box.
    starts : int
        Number of starts; the budget is split evenly between those still to run.
    learning_rate : float
        Adam's step (in box units).
    tol, window : float, int
        The stopping rule of each start (:func:`converged`).
    x0 : array_like, optional
        The first start (e.g. a model seed, :mod:`agents.seeding`); the others are random.

    Notes
    -----
    Every objective-and-gradient evaluation costs the env's ``gradient_cost`` simulations
    (:class:`GradientOracle`); a budget below one evaluation is refused before anything runs.
    """

    name = "gradient"
    METHODS = ("lbfgsb", "adam")

    def __init__(self, *, method: str = "lbfgsb", starts: int = 4, learning_rate: float = 0.05,
                 tol: float = 1e-3, window: int = 3, x0=None) -> None:
        if method not in self.METHODS:
            raise ConfigError(f"method must be one of {self.METHODS}, got {method!r}")
        if not learning_rate > 0:
            raise ConfigError(f"learning_rate must be positive, got {learning_rate!r}")
        self.method = method
        self.starts = check_int(starts, "starts", 1)
        self.learning_rate = float(learning_rate)
        if not (np.isfinite(tol) and tol >= 0):
            raise ConfigError(f"tol must be a non-negative number, got {tol!r}")
        self.tol, self.window = float(tol), check_int(window, "window", 1)
        self.x0 = None if x0 is None else [float(v) for v in np.ravel(x0)]

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        oracle = GradientOracle(env, evaluator)
        if oracle.gradients_left < 1:
            raise ConfigError(f"budget {evaluator.budget} is below one gradient evaluation "
                              f"({oracle.cost} simulations on this env); give at least {oracle.cost}")
        rng = np.random.default_rng(seed)
        starts = start_points(rng, evaluator.param_dim, self.starts, self.x0)
        values: list[list[float]] = []
        done = []
        for i, x in enumerate(starts):
            evals = oracle.gradients_left // (self.starts - i)
            if evals < 1:
                continue
            values.append([])
            run = self._lbfgsb if self.method == "lbfgsb" else self._adam
            done.append(run(oracle, x, evals, values[-1]))
        all_done = bool(done) and all(done)
        evaluator.result.extras.update(gradient_cost=oracle.cost, starts_run=len(done), converged=all_done,
                                       stop="converged" if all_done else "budget",
                                       simulations=evaluator.result.n_simulations, values=values)

    def _lbfgsb(self, oracle: GradientOracle, x: np.ndarray, evals: int, values: list[float]) -> bool:
        """L-BFGS-B from ``x``; True if it stopped on the rule (each iteration's value in ``values``)."""
        def fun(p):
            value, grad = oracle.value_and_gradient(p)
            return -value[0], -grad[0]

        def callback(intermediate_result):
            values.append(-float(intermediate_result.fun))
            if converged(values, self.tol, self.window):
                raise StopIteration

        try:
            minimize(fun, x, jac=True, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * x.size, callback=callback,
                     options={"maxfun": evals, "maxiter": evals, "ftol": 0.0, "gtol": 1e-12})
        except BudgetExceeded:   # SciPy may overrun maxfun by a line-search step: stop there
            pass
        return converged(values, self.tol, self.window)

    def _adam(self, oracle: GradientOracle, x: np.ndarray, evals: int, values: list[float],
              beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-8) -> bool:
        """Adam from ``x``; True if it stopped on the rule (each step's value in ``values``)."""
        m, v = np.zeros_like(x), np.zeros_like(x)
        for t in range(1, evals + 1):
            value, grad = oracle.value_and_gradient(x)
            values.append(float(value[0]))
            if converged(values, self.tol, self.window):
                return True
            m = beta1 * m + (1 - beta1) * grad[0]
            v = beta2 * v + (1 - beta2) * grad[0] ** 2
            step = (m / (1 - beta1 ** t)) / (np.sqrt(v / (1 - beta2 ** t)) + eps)
            x = np.clip(x + self.learning_rate * step, -1.0, 1.0)
        return False
