"""Discrete H-infinity state feedback by the game (bounded-real) Riccati equation.

The plant is a :class:`~lftgym.control.plant.FeedbackPlant`: ``x+ = A x + B1 w + B2 u``,
``z = C1 x + D11 w + D12 u``. At a level ``gamma``, the game with stage cost
``|z|^2 - gamma^2 |w|^2`` (``u`` minimises, ``w`` maximises after ``u`` is chosen) has the value
``x' X x``, where ``X`` is the stabilising solution of the discrete algebraic Riccati equation::

    X = A' X A + Q - (A' X B + S) (R + B' X B)^-1 (B' X A + S'),
    B = [B1 B2],  Q = C1' C1,  S = C1' [D11 D12],
    R = [D11 D12]' [D11 D12] - diag(gamma^2 I, 0).

A state feedback ``u = K x`` with closed-loop H-infinity norm below ``gamma`` exists iff

(a) the stabilising solution exists: ``A + B F`` is Schur for ``F = -(R + B'XB)^-1 (B'XA + S')``,
(b) ``X >= 0``,
(c) ``gamma^2 I - D11' D11 - B1' X B1 > 0`` (``w`` is chosen after ``u``: state feedback, not
    full information),

and the central controller ``K`` (the last ``nu`` rows of ``F``) then reaches it. ``R`` and ``S``
carry any ``D12' D12 != I`` and ``D12' C1 != 0``: the standard normalisation of ``u`` and ``z``
turns this equation into the normalised one, so it is the same solution and gain; it needs only
``D12`` of full column rank. The equation is solved by :func:`scipy.linalg.solve_discrete_are`
(QZ on the extended symplectic pencil, which takes the indefinite ``R``); every solution is then
checked against (a)-(c) and its residual, because near the optimal level the solver returns a
matrix for levels below it too (a non-stabilising subspace, symmetrised). The optimal level is
found by bisection on those checks, and the design at a margin above it is certified
independently of the Riccati solve (:func:`certify_state_feedback`).

References
----------
T. Basar, P. Bernhard, *H-infinity Optimal Control and Related Minimax Design Problems*,
2nd ed., Birkhauser (1995), ch. 3 (discrete time, perfect state measurements).
A. A. Stoorvogel, *The H-infinity Control Problem: A State Space Approach*, Prentice Hall (1992).
P. Van Dooren, "A generalized eigenvalue approach for solving Riccati equations", SIAM J. Sci.
Stat. Comput. 2 (1981) 121-135.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from lftgym.control.hinf import hinf_norm
from lftgym.control.plant import FeedbackPlant
from lftgym.errors import ConfigError, SynthesisError
from lftgym.statespace import StateSpace

#: Largest relative residual of an accepted Riccati solution. Rounding leaves 1e-14 to 4e-14 on
#: the case study's plant; below the optimal level the solver returns a symmetrised non-solution
#: whose residual grows from 0 as the level falls (4.6e-10 at 1e-8 below it, 4.6e-8 at 1e-6).
RESIDUAL_RTOL = 1e-10
#: Smallest distance of the game's closed loop ``A + B F`` from the unit circle. The non-solutions
#: that pass :data:`RESIDUAL_RTOL` (within about 5e-9 below the optimum) have eigenvalues within
#: 1e-9 of the circle; above the optimum the nearest eigenvalue leaves it as ``0.196
#: sqrt(gamma / gamma_opt - 1)`` on the case study, so the verdict flips at ``gamma_opt (1 + 3e-13)``,
#: far from any rounding (the verdict is the same on every machine).
STABILITY_GAP = 1e-7
#: ``X >= 0`` and the concavity in ``w`` are tested to this fraction of ``max |X|`` and ``gamma^2``.
DEFINITE_RTOL = 1e-10
#: The certificate's bounded-real matrix must be negative definite by this fraction of its norm
#: (``eigvalsh`` rounds to about 1e-15 of it).
CERTIFICATE_RTOL = 1e-12


@dataclass(frozen=True)
class GameSolution:
    """The game Riccati equation at one level.

    Attributes
    ----------
    gamma : float
    X : array (n, n) or None
        The stabilising solution (None where the solver failed).
    F : array (nw + nu, n) or None
        ``[L; K]``: the worst-case disturbance gain and the central controller's gain.
    failure : str or None
        Why the level is not reached (None: conditions (a)-(c) hold and ``A + B2 K`` is Schur).
    """

    gamma: float
    X: np.ndarray | None
    F: np.ndarray | None
    failure: str | None

    @property
    def reached(self) -> bool:
        """Whether a state feedback reaches the level (see the module docstring)."""
        return self.failure is None

    def gain(self, n_disturbance: int) -> np.ndarray:
        """The central controller's gain ``K`` (the rows of ``F`` after the disturbance's)."""
        return self.F[n_disturbance:]


def solve_game_riccati(plant: FeedbackPlant, gamma: float) -> GameSolution:
    """Solve the game Riccati equation at ``gamma`` and check conditions (a)-(c).

    A plant without controls (``B2`` with no columns) gives the bounded-real Riccati equation of
    ``(A, B1, C1, D11)``, whose conditions say that its H-infinity norm is below ``gamma``.
    """
    A, B1, C1 = plant.A, plant.B1, plant.C1
    B = np.hstack([B1, plant.B2])
    D = np.hstack([plant.D11, plant.D12])
    nw = plant.n_disturbance
    R = D.T @ D
    R[:nw, :nw] -= gamma**2 * np.eye(nw)
    Q, S = C1.T @ C1, C1.T @ D
    try:
        X = sla.solve_discrete_are(A, B, Q, R, s=S)
    except (np.linalg.LinAlgError, ValueError) as exc:
        return GameSolution(gamma, None, None, f"the Riccati equation has no stabilising solution ({exc})")
    if not np.isfinite(X).all():
        return GameSolution(gamma, None, None, "the Riccati solution is not finite")
    G = B.T @ X @ A + S.T
    try:
        F = -np.linalg.solve(R + B.T @ X @ B, G)
    except np.linalg.LinAlgError:
        return GameSolution(gamma, X, None, "R + B'XB is singular at the Riccati solution")
    AXA, quad = A.T @ X @ A, G.T @ -F
    scale = sum(np.linalg.norm(M) for M in (AXA, X, quad, Q))
    residual = np.linalg.norm(AXA - X - quad + Q) / scale
    if not residual <= RESIDUAL_RTOL:
        return GameSolution(gamma, X, F, f"the Riccati solution's relative residual is {residual:.1e} "
                                         f"(above {RESIDUAL_RTOL:g}): no stabilising solution")
    game_radius = float(np.abs(np.linalg.eigvals(A + B @ F)).max())
    if not game_radius <= 1.0 - STABILITY_GAP:
        return GameSolution(gamma, X, F, f"the Riccati solution is not stabilising (A + B F has "
                                         f"spectral radius {game_radius:.9f})")
    x_eig = np.linalg.eigvalsh(X)
    if x_eig.min() < -DEFINITE_RTOL * max(np.abs(x_eig).max(), np.finfo(float).tiny):
        return GameSolution(gamma, X, F, f"the Riccati solution is not positive semidefinite "
                                         f"(smallest eigenvalue {x_eig.min():.3e})")
    concavity = gamma**2 * np.eye(nw) - plant.D11.T @ plant.D11 - B1.T @ X @ B1
    if not np.linalg.eigvalsh(concavity).min() > DEFINITE_RTOL * gamma**2:
        return GameSolution(gamma, X, F, "gamma^2 I - D11'D11 - B1'XB1 is not positive definite")
    loop_radius = float(np.abs(np.linalg.eigvals(A + plant.B2 @ F[nw:])).max())
    if not loop_radius < 1.0:
        return GameSolution(gamma, X, F, f"the central controller's loop A + B2 K is not Schur "
                                         f"(spectral radius {loop_radius:.9f})")
    return GameSolution(gamma, X, F, None)


def optimal_level(plant: FeedbackPlant, *, rtol: float = 1e-9, gamma_max: float = 1e6) -> GameSolution:
    """The optimal state-feedback level by bisection on :func:`solve_game_riccati`'s verdict.

    From ``gamma = 1`` the level is doubled until reached (at most ``gamma_max``) and halved while
    reached, down to ``sigma_max(D11)`` (never reached: the loop's gain at infinite frequency is
    ``D11``); then bisected until the bracket is ``rtol`` of its top. Returns the solution at the
    top, the lowest level found reached: the optimum lies in ``[gamma (1 - rtol), gamma]``, up
    to the verdict's own resolution (:data:`STABILITY_GAP`).

    Raises
    ------
    SynthesisError
        If no level up to ``gamma_max`` is reached (with the reason at ``gamma_max``).
    """
    floor = float(np.linalg.norm(plant.D11, 2)) if plant.D11.size else 0.0
    top = solve_game_riccati(plant, max(1.0, 2.0 * floor))
    while not top.reached:
        if top.gamma >= gamma_max:
            raise SynthesisError(f"no state feedback reaches an H-infinity level up to gamma_max = "
                                 f"{gamma_max:g}: at that level {top.failure}; check that the controls "
                                 "stabilise the plant and that every unstable mode is weighted in z")
        top = solve_game_riccati(plant, min(2.0 * top.gamma, gamma_max))
    lo = top.gamma
    while True:
        lo = max(0.5 * lo, floor)
        trial = solve_game_riccati(plant, lo) if lo > floor else None
        if trial is None or not trial.reached:
            break
        top = trial
        if top.gamma < 1e-12:
            raise SynthesisError(f"the level {top.gamma:.1e} is reached: w does not reach z, "
                                 "so there is nothing for an H-infinity design to attenuate")
    while top.gamma - lo > rtol * top.gamma:
        trial = solve_game_riccati(plant, 0.5 * (lo + top.gamma))
        if trial.reached:
            top = trial
        else:
            lo = trial.gamma
    return top


def certify_state_feedback(plant: FeedbackPlant, K: np.ndarray, gamma: float) -> float:
    """Certify that ``u = K x`` keeps the closed loop's H-infinity norm below ``gamma``.

    Independent of how ``K`` was found: the loop ``(Acl, B1, Ccl, D11)`` must be Schur, its
    frequency sweep (:func:`~lftgym.control.hinf.hinf_norm`) ``nu`` below ``gamma``, and some
    ``X > 0`` must make the bounded-real matrix::

        [Acl B1; Ccl D11]' diag(X, I) [Acl B1; Ccl D11] - diag(X, gamma^2 I)

    negative definite (by :data:`CERTIFICATE_RTOL` of its norm): by Schur complements, the same
    condition as the bounded real lemma's LMI (:func:`~lftgym.control.lmi.brl_matrix`) at
    ``Q = gamma X^-1``, and better scaled. ``X`` is the bounded-real Riccati solution
    of the loop with the outputs ``sqrt(eps) x`` added, ``eps = (gamma^2 - nu^2) / (2 g^2)`` with
    ``g`` the norm from ``w`` to ``x``: that loop's norm stays below ``gamma``, and its ``eps I``
    makes the inequality strict (the construction in the proof of the strict bounded real lemma).

    Returns
    -------
    float
        ``nu``, the frequency sweep's H-infinity norm of the loop.

    Raises
    ------
    SynthesisError
        If any of the three fails, with the numbers.
    """
    loop = plant.closed_loop(K, 1.0)
    n = loop.n
    if not loop.is_stable():
        raise SynthesisError(f"the closed loop is not Schur stable (spectral radius "
                             f"{np.abs(loop.poles).max():.9f}); the gain is not a stabilising design")
    norm = hinf_norm(loop)[0]
    if not norm < gamma:
        raise SynthesisError(f"the closed loop's H-infinity norm {norm:.9g} is not below the design "
                             f"level {gamma:.9g}; the design is wrong, report it with the plant")
    state_gain = hinf_norm(StateSpace(loop.A, loop.B, np.eye(n), np.zeros((n, loop.nu)), 1.0))[0]
    eps = (gamma**2 - norm**2) / (2.0 * state_gain**2)
    strict = FeedbackPlant(loop.A, loop.B, np.zeros((n, 0)), np.vstack([loop.C, np.sqrt(eps) * np.eye(n)]),
                           np.vstack([loop.D, np.zeros((n, loop.nu))]), np.zeros((loop.ny + n, 0)))
    sol = solve_game_riccati(strict, gamma)
    if not sol.reached:
        raise SynthesisError(f"no bounded-real certificate at level {gamma:.9g} (norm {norm:.9g}): "
                             f"{sol.failure}; use a larger gamma_margin")
    X = sol.X
    M = np.block([[loop.A, loop.B], [loop.C, loop.D]])
    N = M.T @ sla.block_diag(X, np.eye(loop.ny)) @ M - sla.block_diag(X, gamma**2 * np.eye(loop.nu))
    eig = np.linalg.eigvalsh(0.5 * (N + N.T))
    if not (np.linalg.eigvalsh(X).min() > 0 and eig.max() < -CERTIFICATE_RTOL * np.abs(eig).max()):
        raise SynthesisError(f"the bounded-real matrix at level {gamma:.9g} is not negative definite "
                             f"(largest eigenvalue {eig.max():.3e} of norm {np.abs(eig).max():.3e}); "
                             "use a larger gamma_margin")
    return norm


class HinfStateFeedback:
    """Discrete-time H-infinity state feedback ``u = K x`` by the game Riccati equation.

    Finds the optimal level ``gamma_opt`` (:func:`optimal_level`), then designs the central
    controller at ``(1 + gamma_margin) gamma_opt`` and certifies it
    (:func:`certify_state_feedback`).

    Parameters
    ----------
    gamma_margin : float
        Relative margin of the design level above the optimum (> 0: at the optimum itself the
        Riccati solution is not stabilising).
    gamma_max : float
        Highest level tried before the plant is declared not stabilisable.
    rtol : float
        Relative tolerance of the bisection for ``gamma_opt``.

    Attributes
    ----------
    K_ : array (nu, n)
        The gain.
    gamma_opt_ : float
        Optimal level (the lowest level found reached; the optimum is within ``rtol`` below it).
    gamma_ : float
        The design level ``(1 + gamma_margin) gamma_opt_``, certified for ``K_``.
    norm_ : float
        The closed loop's H-infinity norm by frequency sweep (below ``gamma_``).
    X_ : array (n, n)
        The Riccati solution at ``gamma_``.
    closed_loop_ : StateSpace
        ``(A + B2 K, B1, C1 + D12 K, D11)``.

    References
    ----------
    Basar & Bernhard (1995), ch. 3. The paper (Sinha, Muniraj, Farhood) designs its UAS controller
    by the LMIs of Gahinet & Apkarian (1994), whose optimal level is this one
    (:func:`~lftgym.control.lmi.lmi_optimal_level`); this route is exact to rounding, so the gain
    does not depend on an SDP solver's accuracy.
    """

    def __init__(self, *, gamma_margin: float = 0.05, gamma_max: float = 1e6, rtol: float = 1e-9) -> None:
        if not gamma_margin > 0:
            raise ConfigError(f"gamma_margin must be > 0 (the central controller does not exist at the "
                              f"optimal level), got {gamma_margin}")
        if not gamma_max > 0:
            raise ConfigError(f"gamma_max must be positive, got {gamma_max}")
        if not 0 < rtol < 1e-2:
            raise ConfigError(f"rtol must lie in (0, 0.01), got {rtol}")
        self.gamma_margin = float(gamma_margin)
        self.gamma_max = float(gamma_max)
        self.rtol = float(rtol)

    def fit(self, plant: StateSpace, n_control: int) -> HinfStateFeedback:
        """Synthesise the gain for ``plant`` whose last ``n_control`` inputs are the controls."""
        p = FeedbackPlant.split(plant, n_control)
        weight = np.linalg.eigvalsh(p.D12.T @ p.D12)
        if not weight.min() > 1e-12 * max(weight.max(), np.finfo(float).tiny):
            raise SynthesisError("D12 is not of full column rank (a control is not weighted in z), so "
                                 "the synthesis is singular; give every control a weight in z")
        self.gamma_opt_ = optimal_level(p, rtol=self.rtol, gamma_max=self.gamma_max).gamma
        self.gamma_ = (1.0 + self.gamma_margin) * self.gamma_opt_
        sol = solve_game_riccati(p, self.gamma_)
        if not sol.reached:
            raise SynthesisError(f"the level {self.gamma_:.9g} above the optimum {self.gamma_opt_:.9g} "
                                 f"is not reached: {sol.failure}")
        self.K_, self.X_ = sol.gain(p.n_disturbance), sol.X
        self.norm_ = certify_state_feedback(p, self.K_, self.gamma_)
        self.closed_loop_ = p.closed_loop(self.K_, plant.dt)
        return self
