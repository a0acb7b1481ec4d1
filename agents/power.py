"""The power and Lanczos iterations for the l2 gain of the parametrised input class (``power``).

With ``d = P a`` the parametrisation (linear inside the box, :mod:`lftgym.envs.gradients`) and
``dy = G(d)`` the pair's input -> output-error map, the ErrorGain objective is
``J(a) = ||G(P a)|| / ||P a||``. Its stationary points satisfy
``(P^T P)^{-1} P^T G'(P a)^T G(P a) = J^2 a``: for an LTI map an eigenvector of the operator
``M = (P^T P)^{-1} P^T G^T G P``, self-adjoint in the inner product ``<a, b> = a^T P^T P b``,
and for a nonlinear map the fixed point of the power algorithm for the l2 gain of Tierno, Murray
and Doyle (1997), in which ``G^T`` is the adjoint of the linearisation along the current
trajectory (Wahlberg, Syberg and Hjalmarsson 2010 run the same iteration on experiments). One
application of ``M`` is a forward run and its adjoint (``gradient_cost`` simulations).

- ``method="lanczos"`` (linear maps, the default there): a Krylov (Lanczos) iteration whose
  simulated vectors are power steps ``M r`` from the current Ritz vector ``r``; the outputs and
  adjoints of the simulated vectors give the Rayleigh-Ritz problem on the Krylov space exactly
  (no extra simulation), so each iteration costs one forward run and one adjoint, and since
  ``M`` is positive semi-definite each simulated vector's ratio is at least its Ritz vector's.
- ``method="power"`` (nonlinear maps, or ``d`` affine in the parameters): the Tierno-Murray-Doyle
  iteration ``a <- (P^T P)^+ P^T G'(P a)^T G(P a)``, rescaled (to the box, or to the previous
  input norm) and projected onto the box, with random restarts when it stalls. ``starts``
  iterates advance together: one batched forward run and one batched adjoint per iteration. On
  the compiled UAS path each row costs about what it does alone (its time loop is compiled per
  row, :class:`lftgym.backend.Scan`), so the batch saves the per-call overhead only:
  ``benchmarks/bench_falsification.py`` prints the wall time per simulation with 1 and 8 starts.

Stopping rule (both methods; the result's extras say which ended the search): an iterate has
converged when its Rayleigh quotient (the objective ``J``, whose square is the quotient of
``M``) changed by at most ``tol`` relative over its last ``window`` iterations
(``max - min <= tol J`` over ``window + 1`` values); Lanczos also stops when its Ritz residual
vanishes. The search ends when every iterate has converged (``converged = True``) or when the
budget has no room for another iteration (``converged = False``); ``simulations`` is what it used,
``values`` each iterate's objective per iteration (the convergence curve).

Parameter bounds: every simulated vector lies in the box (the ratio of a linear map is invariant
to scaling, so the Lanczos vectors are scaled to ``max |a| = 1``). The envelope constraint (UAS
pairs): an iterate whose run leaves H is shrunk until its run stays valid over the horizon.

References
----------
Tierno, J. E., Murray, R. M., Doyle, J. C. (1997): the power algorithm for the l2 gain of a
nonlinear system ("An efficient algorithm for performance analysis of nonlinear control systems").
Wahlberg, B., Syberg, M. B., Hjalmarsson, H. (2010), "Non-parametric methods for L2-gain
estimation using iterative experiments", Automatica 46.
"""

from __future__ import annotations

import numpy as np

from agents.base import Agent, CountingEvaluator, check_int
from agents.gradient import GradientOracle, converged, start_points
from lftgym.envs.gradients import is_linear, parametrisation_gram
from lftgym.errors import ConfigError

METHODS = ("auto", "lanczos", "power")
SCALES = ("box", "norm")


def gram_pinv(gram: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Pseudo-inverse of the symmetric ``P^T P`` on its range (parameters without effect get 0)."""
    s, U = np.linalg.eigh(gram)
    keep = s > rcond * max(s.max(), 0.0)
    return (U[:, keep] / s[keep]) @ U[:, keep].T


def _to_box(a: np.ndarray) -> np.ndarray:
    peak = np.max(np.abs(a))
    return a / peak if peak > 0 else a


def lanczos(oracle: GradientOracle, x0: np.ndarray, gram: np.ndarray, *, tol: float = 1e-12,
            rule: tuple[float, int] = (1e-6, 3)) -> dict:
    """Run the Ritz-power Lanczos iteration (module docstring) until convergence or the budget.

    Returns ``ritz_value`` (the last Ritz value: the estimate of the supremum of the ratio on the
    Krylov space), ``converged``, ``values`` (the Ritz values per iteration).
    """
    pinv = gram_pinv(gram)
    x = _to_box(pinv @ (gram @ x0))
    X, outputs, adjoints, values = [], [], [], []
    theta, done = 0.0, False
    while oracle.gradients_left >= 1:
        traj = oracle.simulate(x)
        X.append(x)
        outputs.append(traj.pair.dy[0].ravel())
        adjoints.append(oracle.adjoint(traj, traj.pair.dy)[0])
        Xa, Fa, Ga = np.array(X), np.array(outputs), np.array(adjoints)
        H, S = Fa @ Fa.T, Xa @ gram @ Xa.T
        s, U = np.linalg.eigh(S)
        keep = s > 1e-13 * s.max()
        W = U[:, keep] / np.sqrt(s[keep])
        lam, Z = np.linalg.eigh(W.T @ H @ W)
        y = W @ Z[:, -1]
        theta = float(np.sqrt(max(lam[-1], 0.0)))
        values.append(theta)
        ritz = Xa.T @ y
        step = pinv @ (Ga.T @ y)                     # M applied to the Ritz vector
        residual = step - lam[-1] * ritz
        if (residual @ gram @ residual <= tol * max(lam[-1], 1e-300) ** 2 * (ritz @ gram @ ritz)
                or converged(values, *rule)):
            x, done = _to_box(ritz), True           # the Ritz vector is (to the rule) exact
            break
        x = _to_box(step)
    else:
        x = _to_box(ritz) if X else x
    if oracle.evaluator.remaining >= 1:            # record the final Ritz vector's own run
        oracle.simulate(x)
    return {"ritz_value": theta, "converged": done, "values": values}


def tmd_power(oracle: GradientOracle, rng: np.random.Generator, x0: np.ndarray, gram: np.ndarray, *,
              scale: str = "box", patience: int = 3, shrink: float = 0.7,
              rule: tuple[float, int] = (1e-3, 3)) -> dict:
    """The Tierno-Murray-Doyle power iteration on a block of iterates ``x0`` (starts, dim),
    projected on the box, until each has converged (``rule = (tol, window)``) or the budget.

    Per iteration, the iterates not yet converged are simulated in one batch and those whose run
    is valid over the horizon get one batched adjoint. A run whose valid prefix ends before the
    horizon (it left the envelope H: not a witness over the whole horizon) is not continued by an
    adjoint: its iterate is shrunk by ``shrink`` (and so is the amplitude of its later iterates)
    and simulated again. An iterate that stalls ``patience`` iterations without improving (and
    has not converged) restarts at random. Returns ``restarts``, ``converged`` (every iterate),
    ``starts_converged`` and ``values`` (per iterate, the objective at each adjoint iteration).
    """
    pinv = gram_pinv(gram)
    x = np.array([_to_box(v) if scale == "box" else np.clip(v, -1.0, 1.0) for v in np.atleast_2d(x0)])
    n = x.shape[0]
    best, stall = np.full(n, -np.inf), np.zeros(n, dtype=int)
    amplitude, restarts = np.ones(n), 0
    values: list[list[float]] = [[] for _ in range(n)]
    done = np.zeros(n, dtype=bool)
    while not done.all():
        todo = np.flatnonzero(~done)
        todo = todo[np.argsort(-best[todo], kind="stable")][:oracle.gradients_left]   # best first
        if todo.size == 0:
            break
        traj = oracle.simulate(x[todo])
        ended = traj.ended
        x[todo[ended]] *= shrink
        amplitude[todo[ended]] *= shrink
        run = np.flatnonzero(~ended)
        if run.size == 0:
            continue
        directions = oracle.adjoint(traj.take(run), traj.pair.dy[run]) @ pinv.T
        for j, i in zip(run, todo[run]):
            value = -np.inf if traj.diverged[j] else float(traj.objective[j])
            values[i].append(value)
            stall[i] = 0 if value > best[i] * (1 + 1e-9) else stall[i] + 1
            best[i] = max(best[i], value)
            direction = directions[np.searchsorted(run, j)]
            if np.isfinite(value) and converged(values[i], *rule):
                done[i] = True
            elif stall[i] >= patience or not np.any(direction) or not np.all(np.isfinite(direction)):
                x[i] = amplitude[i] * rng.uniform(-1.0, 1.0, x.shape[1])
                stall[i], best[i], restarts = 0, -np.inf, restarts + 1
                values[i] = []
            elif scale == "box":
                x[i] = amplitude[i] * _to_box(direction)
            else:
                norm_x, norm_dir = np.sqrt(x[i] @ gram @ x[i]), np.sqrt(direction @ gram @ direction)
                x[i] = np.clip(direction * (norm_x / norm_dir if norm_dir > 0 else 1.0), -1.0, 1.0)
    return {"restarts": restarts, "converged": bool(done.all()), "starts_converged": int(done.sum()),
            "values": values}


class PowerIteration(Agent):
    """The power / Lanczos iteration for the l2 gain (``agents.make("power")``).

    Parameters
    ----------
    method : {"auto", "lanczos", "power"}
        ``auto``: Lanczos where the objective is a generalised Rayleigh quotient (a linear pair,
        ``d`` linear in the parameters), the Tierno-Murray-Doyle power iteration elsewhere.
    scale : {"box", "norm"}
        Power iteration only: rescale each iterate to the box (``max |a| = 1``) or to the
        previous input norm (Tierno et al.'s fixed-norm iteration), then clip to the box.
    patience : int
        Power iteration only: restart at random after this many iterations without improvement.
    starts : int
        Power iteration only: iterates advanced together in one batch (the first is ``x0``
        where given, the others uniform at random).
    tol, window : float, int
        The stopping rule (module docstring): relative change of the objective over the last
        ``window`` iterations at most ``tol``.
    x0 : array_like, optional
        The start (e.g. a model seed, :mod:`agents.seeding`); default uniform at random.

    Notes
    -----
    One iteration of one iterate costs the env's ``gradient_cost`` simulations (a forward run and
    its adjoint, :class:`~agents.gradient.GradientOracle`); the Lanczos iteration spends one more
    to simulate its final Ritz vector when the budget allows. A budget below one iteration and an
    env without an adjoint are refused (:class:`ConfigError`) before anything runs. The result's
    extras: ``method``, ``gradient_cost``, ``converged``, ``stop`` (``"converged"`` or
    ``"budget"``), ``simulations``, ``values``, and ``ritz_value`` (Lanczos) or ``restarts``.
    """

    name = "power"

    def __init__(self, *, method: str = "auto", scale: str = "box", patience: int = 3,
                 starts: int = 4, tol: float = 1e-3, window: int = 3, x0=None) -> None:
        if method not in METHODS:
            raise ConfigError(f"method must be one of {METHODS}, got {method!r}")
        if scale not in SCALES:
            raise ConfigError(f"scale must be one of {SCALES}, got {scale!r}")
        self.method = method
        self.scale = scale
        self.patience = check_int(patience, "patience", 1)
        self.starts = check_int(starts, "starts", 1)
        self.window = check_int(window, "window", 1)
        if not (np.isfinite(tol) and tol >= 0):
            raise ConfigError(f"tol must be a non-negative number, got {tol!r}")
        self.tol = float(tol)
        self.x0 = None if x0 is None else [float(v) for v in np.ravel(x0)]

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        oracle = GradientOracle(env, evaluator)
        if oracle.gradients_left < 1:
            raise ConfigError(f"budget {evaluator.budget} is below one power iteration ({oracle.cost} "
                              f"simulations on this env: a forward run and its adjoint); give at least "
                              f"{oracle.cost}")
        linear = is_linear(env)
        method = ("lanczos" if linear else "power") if self.method == "auto" else self.method
        if method == "lanczos" and not linear:
            raise ConfigError("method='lanczos' needs a linear pair with d linear in the parameters; "
                              "use method='power' (or 'auto') on this env")
        rng = np.random.default_rng(seed)
        gram = parametrisation_gram(env)
        extras = {"method": method, "gradient_cost": oracle.cost}
        if method == "lanczos":
            x0 = start_points(rng, evaluator.param_dim, 1, self.x0)[0]
            extras.update(lanczos(oracle, x0, gram))
        else:
            x0 = start_points(rng, evaluator.param_dim, self.starts, self.x0)
            extras.update(tmd_power(oracle, rng, x0, gram, scale=self.scale, patience=self.patience,
                                    rule=(self.tol, self.window)))
        extras.update(stop="converged" if extras["converged"] else "budget",
                      simulations=evaluator.result.n_simulations)
        evaluator.result.extras.update(extras)
