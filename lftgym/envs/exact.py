"""The exact answer of the ErrorGain benchmark for LTI pairs: a generalised symmetric eigenproblem."""

from __future__ import annotations

import numpy as np

from lftgym.envs.error_gain import ErrorGain
from lftgym.envs.pairs import LTIPair
from lftgym.errors import ConfigError


def exact_gain(env) -> tuple[float, np.ndarray]:
    """Supremum of the ErrorGain objective over the parametrised inputs, and a maximiser.

    For an LTI pair, the disturbance is linear in the parameters, ``d = L p`` (the searched box is
    symmetric about 0 and the signals are held or interpolated from 0), and the error output is
    ``delta y = T d`` with ``T`` the block-Toeplitz matrix of the error system's Markov parameters
    over the horizon. The squared objective of eq. (14) is the Rayleigh quotient
    ``p^T (F^T F) p / p^T (L^T L) p`` with ``F = T L``, whose supremum is the largest eigenvalue
    of the pencil ``(F^T F, L^T L)``; its eigenvector is a maximiser. The ratio is invariant to
    scaling ``p``, so the box does not bind: the maximiser is scaled to ``max |p| = 1``.

    ``F`` is computed by simulating the error system (an independent code path from the
    environment's own simulation) on the columns of ``L``.

    Parameters
    ----------
    env : gymnasium.Env
        An ErrorGain environment (possibly wrapped) with an :class:`LTIPair`.

    Returns
    -------
    gain : float
        ``sup_p ||delta y|| / ||d||`` over the parametrised inputs.
    params : array (param_dim,)
        A maximiser in [-1, 1] (``env.unwrapped.evaluate(params)`` returns ``gain``).

    Raises
    ------
    ConfigError
        For an environment without an exact answer (not an LTI ErrorGain pair, or a signal box
        that is not symmetric about 0, so that d is not linear in the parameters).

    References
    ----------
    Sinha, Muniraj, Farhood, eq. (14).
    """
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, ErrorGain) or not isinstance(base.pair, LTIPair):
        raise ConfigError(f"exact_gain needs an ErrorGain environment with an LTI pair, got "
                          f"{type(base).__name__}" + (f" with a {type(base.pair).__name__}"
                                                      if isinstance(base, ErrorGain) else "")
                          + "; no exact answer is known for nonlinear pairs")
    P = base.param_dim
    offset = base.full_signals(base.signal_history(np.zeros(P)))[0]
    if np.any(offset != 0.0):
        raise ConfigError("the disturbance is not linear in the parameters (a signal box is not "
                          "symmetric about 0 or a signal starts from a non-zero value); exact_gain "
                          "needs d = L p")
    columns = base.full_signals(base.signal_history(np.eye(P)))        # (P, N, nu) = columns of L
    _, dy = base.pair.error_system().simulate(columns)                  # (P, N, ny) = columns of F
    L = columns.reshape(P, -1).T
    F = dy.reshape(P, -1).T
    gram_d, gram_e = L.T @ L, F.T @ F
    # restrict to the range of L (directions with d != 0), then an ordinary symmetric eigenproblem
    s, U = np.linalg.eigh(gram_d)
    keep = s > s.max() * 1e-12
    W = U[:, keep] / np.sqrt(s[keep])
    lam, Z = np.linalg.eigh(W.T @ gram_e @ W)
    p = W @ Z[:, -1]
    p = p / np.max(np.abs(p))
    return float(np.sqrt(max(lam[-1], 0.0))), p
