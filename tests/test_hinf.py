"""Discrete H-infinity: norms against exact answers, the Riccati synthesis against LMIs and exact optima."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from lftgym import StateSpace
from lftgym.control import HinfStateFeedback, bounded_real_gamma, hinf_norm, lmi_optimal_level
from lftgym.control.plant import FeedbackPlant
from lftgym.control.riccati import certify_state_feedback, solve_game_riccati
from lftgym.errors import ConfigError, ShapeError, SynthesisError

# No solve may be accepted, or warn, as inaccurate: cvxpy's "Solution may be inaccurate" fails the test.
pytestmark = pytest.mark.filterwarnings("error::UserWarning")


def random_plant(seed: int, n: int = 4, nw: int = 2, nu: int = 1, unstable: bool = True,
                 general: bool = False) -> StateSpace:
    """A random plant; ``general`` gives D11 != 0, D12' C1 != 0 and D12' D12 != I."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    radius = np.abs(np.linalg.eigvals(A)).max()
    A *= (1.15 if unstable else 0.8) / radius
    B1, B2 = rng.normal(size=(n, nw)), rng.normal(size=(n, nu))
    if general:
        C1, D11, D12 = rng.normal(size=(3, n)), 0.3 * rng.normal(size=(3, nw)), rng.normal(size=(3, nu))
    else:
        C1 = np.vstack([np.eye(n)[:2], np.zeros((nu, n))])
        D11 = np.zeros((2 + nu, nw))
        D12 = np.vstack([np.zeros((2, nu)), np.eye(nu)])
    return StateSpace(A, np.hstack([B1, B2]), C1, np.hstack([D11, D12]), 0.1)


def value_iteration_gain(plant: FeedbackPlant, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """``(X, K)`` by iterating the game's Riccati recursion (dynamic programming) from ``X = 0``.

    Independent of scipy's pencil: ``X_{k+1}`` is the value of the one-step game with terminal
    cost ``X_k``, which increases to the stabilising solution for a level above the optimum.
    Stops when a step changes ``X`` by 1e-15 of its size (the remaining error is that over
    ``1 - rho^2``, about 3e-13 for the case study's slowest mode 0.998).
    """
    A, B = plant.A, np.hstack([plant.B1, plant.B2])
    D = np.hstack([plant.D11, plant.D12])
    nw = plant.n_disturbance
    R = D.T @ D - gamma**2 * np.diag(np.r_[np.ones(nw), np.zeros(plant.B2.shape[1])])
    Q, S = plant.C1.T @ plant.C1, plant.C1.T @ D
    X = np.zeros_like(A)
    for _ in range(200_000):
        G = B.T @ X @ A + S.T
        new = A.T @ X @ A + Q - G.T @ np.linalg.solve(R + B.T @ X @ B, G)
        new = 0.5 * (new + new.T)
        step = np.abs(new - X).max()
        X = new
        if step <= 1e-15 * np.abs(X).max():
            break
    else:
        raise AssertionError("the game Riccati recursion did not converge")
    K = -np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A + S.T)[nw:]
    return X, K


def test_first_order_norm_is_exact():
    # x+ = a x + b w, z = c x: |G(e^jw)| = |c b| / |e^jw - a|, largest at w = 0 for a > 0.
    a, b, c = 0.7, 2.0, 1.5
    sys = StateSpace([[a]], [[b]], [[c]], [[0.0]], 1.0)
    exact = c * b / (1 - a)
    norm, freq = hinf_norm(sys)
    assert norm == pytest.approx(exact, rel=1e-12)
    assert freq == 0.0
    assert bounded_real_gamma(sys) == pytest.approx(exact, rel=1e-5)
    # a < 0 puts the peak at w = pi.
    sys2 = StateSpace([[-a]], [[b]], [[c]], [[0.0]], 1.0)
    norm2, freq2 = hinf_norm(sys2)
    assert norm2 == pytest.approx(exact, rel=1e-12) and freq2 == pytest.approx(np.pi)


def test_analysis_lmi_matches_frequency_sweep():
    sys = random_plant(3, unstable=False)
    sweep, _ = hinf_norm(sys)
    gamma = bounded_real_gamma(sys)
    assert sweep <= gamma * (1 + 1e-9)
    assert gamma == pytest.approx(sweep, rel=1e-4)


@pytest.mark.parametrize("a", [0.5, 2.0, -3.0])
def test_scalar_plant_reaches_its_exact_optimum(a):
    # x+ = a x + w + u, z = [x; u]. A gain k gives |T| = sqrt(1 + k^2) / |e^jw - (a + k)|, largest
    # sqrt(1 + k^2) / (1 - |a + k|); its derivative in c = a + k jumps from negative to positive
    # at c = 0, so the optimum is the deadbeat gain k = -a with level sqrt(1 + a^2) (state feedback
    # needs no dynamics). Here the concavity condition (c) is the one that binds.
    plant = StateSpace([[a]], [[1.0, 1.0]], [[1.0], [0.0]], [[0.0, 0.0], [0.0, 1.0]], 1.0)
    synth = HinfStateFeedback(gamma_margin=0.1, rtol=1e-9).fit(plant, 1)
    exact = np.sqrt(1.0 + a * a)
    # bisection: the optimum lies in [gamma_opt (1 - rtol), gamma_opt]
    assert exact <= synth.gamma_opt_ <= exact * (1 + 1e-9)
    assert synth.gamma_ == pytest.approx(1.1 * synth.gamma_opt_, rel=1e-15)
    assert hinf_norm(synth.closed_loop_)[0] == pytest.approx(synth.norm_, rel=1e-12)
    assert exact < synth.norm_ < synth.gamma_


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("general", [False, True])
def test_riccati_optimum_matches_the_lmi(seed, general):
    plant = random_plant(seed, general=general)
    synth = HinfStateFeedback(gamma_margin=0.1).fit(plant, 1)
    lmi = lmi_optimal_level(plant, 1)
    # The LMI's level is certified for the gain it returned, so it is >= the optimum, and the
    # bisection's level is within rtol = 1e-9 above the optimum: one-sided to rounding.
    assert synth.gamma_opt_ <= lmi * (1 + 2e-9)
    # The LMI's optimum is ill-conditioned (its Q degenerates there): the certified level was 2e-8
    # above with Clarabel 0.11.1 and 1.4e-6 above with 0.7.0, the lowest version pyproject allows.
    assert synth.gamma_opt_ == pytest.approx(lmi, rel=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("general", [False, True])
def test_state_feedback_gain_and_certificate(seed, general):
    plant = random_plant(seed, general=general)
    assert not plant.is_stable()
    synth = HinfStateFeedback(gamma_margin=0.1).fit(plant, 1)
    cl = synth.closed_loop_
    assert np.allclose(cl.A, plant.A + plant.B[:, 2:] @ synth.K_)
    assert cl.is_stable()
    assert synth.gamma_ == pytest.approx(1.1 * synth.gamma_opt_, rel=1e-15)
    sweep, _ = hinf_norm(cl)
    assert sweep == pytest.approx(synth.norm_, rel=1e-12) and sweep < synth.gamma_
    # A second route to the gain: the game's dynamic-programming recursion, not scipy's pencil.
    # Both are exact to rounding (1e-14 apart here); 1e-9 leaves room for the recursion's stopping error.
    X, K = value_iteration_gain(FeedbackPlant.split(plant, 1), synth.gamma_)
    assert np.abs(K - synth.K_).max() <= 1e-9 * np.abs(K).max()
    assert np.abs(X - synth.X_).max() <= 1e-9 * np.abs(X).max()


def test_certificate_is_independent_of_how_the_gain_was_found():
    synth = HinfStateFeedback(gamma_margin=0.5).fit(random_plant(4), 1)
    plant = FeedbackPlant.split(random_plant(4), 1)
    norm = synth.norm_
    # Any stabilising gain is certified at any level above its norm, and refused below it.
    assert certify_state_feedback(plant, synth.K_, 1.001 * norm) == pytest.approx(norm, rel=1e-12)
    with pytest.raises(SynthesisError, match="is not below the design level"):
        certify_state_feedback(plant, synth.K_, 0.999 * norm)
    with pytest.raises(SynthesisError, match="not Schur stable"):
        certify_state_feedback(plant, np.zeros_like(synth.K_), 1e6)


def test_levels_below_the_optimum_are_not_reached():
    plant = random_plant(1)
    synth = HinfStateFeedback(gamma_margin=0.1).fit(plant, 1)
    split = FeedbackPlant.split(plant, 1)
    assert solve_game_riccati(split, synth.gamma_opt_).reached
    for factor in (1 - 1e-6, 0.9, 0.5):
        assert not solve_game_riccati(split, factor * synth.gamma_opt_).reached


def test_unstabilisable_plant_raises():
    # An unstable mode the control cannot reach: no stabilising state feedback exists.
    A = np.diag([1.2, 0.5])
    B = np.array([[1.0, 0.0], [0.0, 1.0]])    # w reaches both, u only the stable state
    C, D = np.vstack([np.eye(2), np.zeros((1, 2))]), np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    with pytest.raises(SynthesisError, match="no state feedback reaches an H-infinity level up to"):
        HinfStateFeedback(gamma_max=1e3).fit(StateSpace(A, B, C, D, 0.1), 1)
    with pytest.raises(SynthesisError, match="full column rank"):    # z = x does not weight u
        HinfStateFeedback().fit(StateSpace(A, B, np.eye(2), np.zeros((2, 2)), 0.1), 1)


def test_bad_input():
    plant = random_plant(0)
    with pytest.raises(ShapeError, match="discrete"):
        HinfStateFeedback().fit(StateSpace(plant.A, plant.B, plant.C, plant.D), 1)
    with pytest.raises(ShapeError, match="n_control"):
        HinfStateFeedback().fit(plant, 3)
    for bad in ({"gamma_margin": 0.0}, {"gamma_margin": -1}, {"gamma_max": 0}, {"rtol": 0.5}):
        with pytest.raises(ConfigError):
            HinfStateFeedback(**bad)
    with pytest.raises(ShapeError, match="unstable"):
        hinf_norm(plant)
    with pytest.raises(ShapeError, match="not Schur stable"):
        bounded_real_gamma(plant)
    with pytest.raises(SynthesisError, match="status 'infeasible"):
        bounded_real_gamma(StateSpace([[0.5]], [[1.0]], [[1.0]], [[0.0]], 1.0), gamma_max=1.0)


def test_an_inaccurate_solve_is_refused_without_a_warning(monkeypatch):
    # What cvxpy does on an inaccurate solve: warn and set the status. The LMI routes raise instead.
    def inaccurate(self, *args, **kwargs):
        import warnings
        warnings.warn("Solution may be inaccurate. Try another solver.", UserWarning)
        self._status = "optimal_inaccurate"

    monkeypatch.setattr(cp.Problem, "solve", inaccurate)
    with pytest.raises(SynthesisError, match="status 'optimal_inaccurate'"):
        bounded_real_gamma(StateSpace([[0.5]], [[1.0]], [[1.0]], [[0.0]], 1.0))
    with pytest.raises(SynthesisError, match="status 'optimal_inaccurate'"):
        lmi_optimal_level(random_plant(0), 1)


def test_sweep_finds_a_sharp_peak_between_grid_points():
    # a mode 1e-4 from the unit circle at an angle between uniform grid points, next to a broad
    # mode that is higher on the uniform grid: the peak is the sharp one (a sweep that zoomed in
    # on the best uniform point found 1508 of 5015)
    def mode(r, th):
        return r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    A = np.zeros((4, 4))
    A[:2, :2], A[2:, 2:] = mode(0.9999, 1.0003), mode(0.99, 2.0)
    B, C = np.array([[1.0], [0.0], [1.0], [0.0]]), np.array([[1.0, 0.0, 30.0, 0.0]])
    w = 1.0003 + np.linspace(-1e-3, 1e-3, 200001)
    resp = C @ np.linalg.solve(np.exp(1j * w)[:, None, None] * np.eye(4) - A, np.broadcast_to(B, (w.size, 4, 1)))
    dense = np.abs(resp).max()
    for k in (1.0, 1e4):
        norm, freq = hinf_norm(StateSpace(A, B * k, C / k, np.zeros((1, 1)), 1.0))
        assert norm == pytest.approx(dense, rel=1e-9) and abs(freq - 1.0003) < 1e-4
