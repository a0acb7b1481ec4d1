"""Exact gradients and adjoint products through the ErrorGain simulators (LTI, small, UAS pairs).

The objective of an :class:`~lftgym.envs.error_gain.ErrorGain` run is ``J(p) = ||dy|| / ||d||``
(eq. (14)) with ``d = P(p)`` the parametrisation of the searched signals
(:meth:`FalsificationEnv.signal_history`: affine inside the box ``[-1, 1]``, clipped outside)
and ``dy = G(d)`` the pair's input -> output-error map. Its gradient is

``grad J = P'(p)^T [ G'(d)^T dy / (||dy|| ||d||) - J d / ||d||^2 ]``,

two vector-Jacobian products: the pair's adjoint ``G'(d)^T`` (:meth:`ErrorPair.adjoint`, a
time-reversed recursion through the Jacobians of the pair's own step map) and the transpose of
the parametrisation (:func:`params_transpose`, segment by segment, each signal through its own
control points only; no horizon x param_dim matrix is formed). Everything is batched over rows
like ``evaluate``.

Functions: :func:`simulate` (forward run kept for the adjoint), :func:`params_adjoint`
(``P'^T (G'^T w + c)``), :func:`evaluate_gradient` (objectives and gradients),
:func:`parametrisation_gram` (``P^T P`` of the linear part, the metric of the power iteration),
:func:`check_gradients` (one clear line for an env without an adjoint), :func:`pair_adjoint`
(the pair's own ``simulate``/``adjoint``, or :class:`~lftgym.envs.uas_gradients.UASAdjoint`).
The valid-prefix rule of the UAS envs (a run counts up to its last valid sample) is kept: the
pair's trajectory is zero after the prefix, and the gradient is that of the prefix's ratio.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lftgym.envs.base import check_batch, tree_take
from lftgym.envs.error_gain import ErrorGain
from lftgym.envs.pairs import PairTrajectory
from lftgym.envs.uas_pair import UASPair
from lftgym.errors import ConfigError


def pair_adjoint(pair, segment_steps: int | None = None):
    """The object with the pair's ``simulate``, ``adjoint``, ``linear`` and ``gradient_cost``:
    the pair itself (LTI, small), :class:`~lftgym.envs.uas_gradients.UASAdjoint` for a UAS pair
    (running ``segment_steps`` samples per call, the env's segments), None for a pair without an
    adjoint."""
    if getattr(pair, "gradient_cost", None) is not None:
        return pair
    if isinstance(pair, UASPair):
        from lftgym.envs.uas_gradients import UASAdjoint
        return UASAdjoint(pair, segment_steps)
    return None


def check_gradients(env) -> ErrorGain:
    """The unwrapped env if it has exact gradients, else :class:`ConfigError` (one line)."""
    base = getattr(env, "unwrapped", env)
    pair = getattr(base, "pair", None)
    if not isinstance(base, ErrorGain) or pair_adjoint(pair) is None:
        what = type(base).__name__ + (f" with a {type(pair).__name__}" if pair is not None else "")
        raise ConfigError(f"{what} has no exact gradient; gradient-based agents need an ErrorGain "
                          "env with an LTIPair, a SmallSystemPair or a UASPair")
    return base


def gradient_cost(env) -> int:
    """Simulations one forward run plus its adjoint count for on ``env`` (the pair's factor)."""
    return int(pair_adjoint(check_gradients(env).pair).gradient_cost)


def params_transpose(env, params: np.ndarray, cotangent: np.ndarray) -> np.ndarray:
    """The transpose of :meth:`FalsificationEnv.signal_history` at ``params``.

    Parameters
    ----------
    env : FalsificationEnv
    params : array (batch, param_dim)
    cotangent : array (batch, horizon, n_signals)
        Cotangent of the searched signals' samples.

    Returns
    -------
    array (batch, param_dim)
        ``(d signal_history / d params)^T cotangent``; the clipping is differentiated as 1 inside
        the closed box and 0 outside.
    """
    base = getattr(env, "unwrapped", env)
    sig, steps = base.signals, base.segment_steps
    actions = base.actions(params)                  # (batch, n_segments, action_dim)
    cot_actions = np.empty_like(actions)
    cot_last = np.zeros((actions.shape[0], sig.n_signals))
    cot_first = np.zeros_like(cot_last)
    for k in range(base.n_segments - 1, -1, -1):
        cot_actions[:, k], cot_last, cot_first = sig.segment_from_actions_transpose(
            actions[:, k], cotangent[:, k * steps:(k + 1) * steps], cot_last, cot_first,
            first_segment=k == 0)
    return cot_actions.reshape(actions.shape[0], -1)[:, base.live]   # transpose of env.actions


@dataclass
class Trajectory:
    """A batch of ErrorGain runs kept for the adjoint (:func:`simulate`).

    Attributes
    ----------
    params : array (batch, param_dim)
    pair : PairTrajectory
        The pair's run (its ``d`` holds all of the pair's signals, unsearched ones at 0).
    objective, error_sq, input_sq : arrays (batch,)
        ``J``, ``||dy||^2`` and ``||d||^2`` over the horizon; a diverged row's objective is the
        env's documented value (that of its last finite segment).
    diverged : array of bool (batch,)
    ended : array of bool (batch,)
        Rows whose valid prefix ended before the horizon (UAS: left H or the scheduling bounds);
        their objective and gradient are those of the prefix.
    """

    params: np.ndarray
    pair: PairTrajectory
    objective: np.ndarray
    error_sq: np.ndarray
    input_sq: np.ndarray
    diverged: np.ndarray
    ended: np.ndarray

    def take(self, rows: np.ndarray) -> Trajectory:
        """The runs ``rows`` (indices) alone, e.g. to take the adjoint of some rows only."""
        rows = np.asarray(rows, dtype=int)
        batch = self.params.shape[0]
        run = self.pair
        pair = dataclasses.replace(run, d=run.d[rows], dy=run.dy[rows], states=tree_take(run.states, rows, batch),
                                   diverged=run.diverged[rows], left_envelope=run.left_envelope[rows],
                                   valid=None if run.valid is None else run.valid[rows],
                                   reason=None if run.reason is None else run.reason[rows])
        return Trajectory(self.params[rows], pair, self.objective[rows], self.error_sq[rows],
                          self.input_sq[rows], self.diverged[rows], self.ended[rows])


def simulate(env, params, *, seed: int | None = None) -> Trajectory:
    """Run ``params`` (batch, param_dim) over the whole horizon with the pair's ``simulate``.

    The objective is the env's (``env._objective`` of the horizon's sums: the same ratio and the
    same guard against a zero input as ``evaluate``, which it matches to rounding); rows that
    diverged get their objective from ``evaluate`` (the value of their last finite segment).
    """
    base = check_gradients(env)
    p = check_batch(params, "params", base.param_dim)
    rng = np.random.default_rng(base.noise_seed if seed is None else seed)
    d = base.full_signals(base.signal_history(p))
    with np.errstate(all="ignore"):
        run = pair_adjoint(base.pair, base.segment_steps).simulate(d, base._draw_noise(rng))
        sums = {"error_sq": np.sum(run.dy ** 2, axis=(1, 2)), "input_sq": np.sum(run.d ** 2, axis=(1, 2))}
        objective, _ = base._objective(sums)
    diverged = np.asarray(run.diverged, dtype=bool) | ~np.isfinite(sums["error_sq"])
    objective = np.where(diverged, 0.0, objective)
    if diverged.any():
        objective[diverged] = base.evaluate(p[diverged], seed=seed)
    ended = np.zeros(p.shape[0], dtype=bool) if run.valid is None else ~run.valid[:, -1]
    return Trajectory(p, run, objective, sums["error_sq"], sums["input_sq"], diverged, ended)


def params_adjoint(env, trajectory: Trajectory, cot_dy: np.ndarray,
                   cot_d: np.ndarray | None = None) -> np.ndarray:
    """``P'(p)^T (G'(d)^T cot_dy + cot_d)``: cotangents of the output error (batch, N, ny) and of
    the pair's input (batch, N, nd) pulled back to the parameters (batch, param_dim)."""
    base = check_gradients(env)
    cot = pair_adjoint(base.pair, base.segment_steps).adjoint(trajectory.pair, cot_dy)
    if cot_d is not None:
        cot = cot + cot_d
    return params_transpose(base, trajectory.params, cot[..., base._columns])


def objective_gradient(env, trajectory: Trajectory) -> np.ndarray:
    """The gradient of ``J = ||dy|| / ||d||`` at a simulated batch (zero on diverged rows and
    where ``d = 0``; the ``||dy||`` term is dropped where ``dy = 0``, a kink of the norm)."""
    e, n = np.sqrt(trajectory.error_sq), np.sqrt(trajectory.input_sq)
    ok = ~trajectory.diverged & (n > 0)
    safe_n = np.where(ok, n, 1.0)
    w_dy = np.where(ok & (e > 0), 1.0 / (np.where(e > 0, e, 1.0) * safe_n), 0.0)
    w_d = np.where(ok, -trajectory.objective / safe_n ** 2, 0.0)
    run = trajectory.pair
    dy = np.where(ok[:, None, None], run.dy, 0.0)
    return params_adjoint(env, trajectory, w_dy[:, None, None] * dy, w_d[:, None, None] * run.d)


def evaluate_gradient(env, params, *, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Objectives and their exact gradients for a batch of parameter vectors.

    Parameters
    ----------
    env : gymnasium.Env
        An :class:`ErrorGain` env (possibly wrapped) whose pair has an adjoint
        (:class:`LTIPair`, :class:`SmallSystemPair`, :class:`UASPair` through
        :class:`~lftgym.envs.uas_gradients.UASAdjoint`); others raise :class:`ConfigError`.
    params : array (batch, param_dim) or (param_dim,)
    seed : int, optional
        Seed of the unsearched randomness, as in ``evaluate``.

    Returns
    -------
    objectives : array (batch,)
        As ``env.evaluate(params)`` (to rounding).
    gradients : array (batch, param_dim)
        ``d objective / d params``; zero on rows that diverged; on rows whose valid prefix ended
        (UAS: left H), the gradient of the prefix's ratio (the prefix length held).

    Notes
    -----
    One call costs ``gradient_cost(env)`` simulations per row (the forward run and the adjoint).
    """
    traj = simulate(env, params, seed=seed)
    return traj.objective, objective_gradient(env, traj)


def parametrisation_offset(env) -> np.ndarray:
    """The pair's input at ``params = 0`` (1, N, nd): zero when ``d`` is linear in the box."""
    base = getattr(env, "unwrapped", env)
    return base.full_signals(base.signal_history(np.zeros(base.param_dim)))


def parametrisation_gram(env) -> np.ndarray:
    """``P^T P`` (param_dim, param_dim) of the parametrisation's linear part inside the box.

    Probed one (segment, control point) index at a time for all signals at once (each signal
    depends only on its own control points), so only ``n_segments * points`` signal histories
    are formed.
    """
    base = getattr(env, "unwrapped", env)
    sig, points, P = base.signals, base.signals.points, base.param_dim
    segment, signal, point = np.unravel_index(np.flatnonzero(base.live),
                                              (base.n_segments, sig.n_signals, points))
    group = segment * points + point                  # the probe that sets each parameter
    probes = np.zeros((base.n_segments * points, P))
    probes[group, np.arange(P)] = 1.0
    columns = base.signal_history(probes) - base.signal_history(np.zeros(P))   # (probes, N, ns)
    gram = np.zeros((P, P))
    for s in range(sig.n_signals):
        mine = np.flatnonzero(signal == s)
        block = columns[group[mine], :, s]
        gram[np.ix_(mine, mine)] = block @ block.T
    return gram


def is_linear(env) -> bool:
    """Whether the objective is a generalised Rayleigh quotient inside the box: a linear pair
    and ``d`` linear in the parameters (no offset)."""
    base = check_gradients(env)
    return bool(pair_adjoint(base.pair).linear) and not np.any(parametrisation_offset(base) != 0.0)
