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
  input norm) and projected onto the box, with random restarts when it stalls.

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
from agents.gradient import GradientOracle, start_points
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


def lanczos(oracle: GradientOracle, x0: np.ndarray, gram: np.ndarray, *, tol: float = 1e-12) -> float:
    """Run the Ritz-power Lanczos iteration (module docstring) until the budget or convergence.

    Returns the last Ritz value (the estimate of the supremum of the ratio on the Krylov space).
    """
    pinv = gram_pinv(gram)
    x = _to_box(pinv @ (gram @ x0))
    X, outputs, adjoints = [], [], []
    theta = 0.0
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
        ritz = Xa.T @ y
        step = pinv @ (Ga.T @ y)                     # M applied to the Ritz vector
        residual = step - lam[-1] * ritz
        if residual @ gram @ residual <= tol * max(lam[-1], 1e-300) ** 2 * (ritz @ gram @ ritz):
            x = _to_box(ritz)                       # invariant subspace: the Ritz vector is exact
            break
        x = _to_box(step)
    else:
        x = _to_box(ritz) if X else x
    if oracle.evaluator.remaining >= 1:            # record the final Ritz vector's own run
        oracle.simulate(x)
    return theta


def tmd_power(oracle: GradientOracle, rng: np.random.Generator, x0: np.ndarray, gram: np.ndarray, *,
              scale: str = "box", patience: int = 3, shrink: float = 0.7) -> int:
    """The Tierno-Murray-Doyle power iteration, projected on the box; returns the restarts made.

    A run whose valid prefix ends before the horizon (it left the envelope H: not a witness over
    the whole horizon) is not continued by an adjoint: the iterate is shrunk by ``shrink`` (and
    so is the amplitude of the later iterates) and simulated again.
    """
    pinv = gram_pinv(gram)
    x = _to_box(x0) if scale == "box" else np.clip(x0, -1.0, 1.0)
    best, stall, restarts, amplitude = -np.inf, 0, 0, 1.0
    while oracle.gradients_left >= 1:
        traj = oracle.simulate(x)
        if traj.ended[0]:
            x, amplitude = shrink * x, shrink * amplitude
            continue
        value = -np.inf if traj.diverged[0] else float(traj.objective[0])
        direction = pinv @ oracle.adjoint(traj, traj.pair.dy)[0]
        stall = 0 if value > best * (1 + 1e-9) else stall + 1
        best = max(best, value)
        if stall >= patience or not np.any(direction) or not np.all(np.isfinite(direction)):
            x = amplitude * rng.uniform(-1.0, 1.0, x.size)
            stall, best, restarts = 0, -np.inf, restarts + 1
            continue
        if scale == "box":
            x = amplitude * _to_box(direction)
        else:
            norm_x, norm_dir = np.sqrt(x @ gram @ x), np.sqrt(direction @ gram @ direction)
            x = np.clip(direction * (norm_x / norm_dir if norm_dir > 0 else 1.0), -1.0, 1.0)
    return restarts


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
    x0 : array_like, optional
        The start (e.g. a model seed, :mod:`agents.seeding`); default uniform at random.

    Notes
    -----
    One iteration costs the env's ``gradient_cost`` simulations (a forward run and its adjoint,
    :class:`~agents.gradient.GradientOracle`); the Lanczos iteration spends one more to simulate
    its final Ritz vector when the budget allows. A budget below one iteration and an env without
    an adjoint are refused (:class:`ConfigError`) before anything runs.
    """

    name = "power"

    def __init__(self, *, method: str = "auto", scale: str = "box", patience: int = 3,
                 x0=None) -> None:
        if method not in METHODS:
            raise ConfigError(f"method must be one of {METHODS}, got {method!r}")
        if scale not in SCALES:
            raise ConfigError(f"scale must be one of {SCALES}, got {scale!r}")
        self.method = method
        self.scale = scale
        self.patience = check_int(patience, "patience", 1)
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
        x0 = start_points(rng, evaluator.param_dim, 1, self.x0)[0]
        gram = parametrisation_gram(env)
        extras = {"method": method, "gradient_cost": oracle.cost}
        if method == "lanczos":
            extras["ritz_value"] = lanczos(oracle, x0, gram)
        else:
            extras["restarts"] = tmd_power(oracle, rng, x0, gram, scale=self.scale, patience=self.patience)
        evaluator.result.extras.update(extras)
