"""Discrete H-infinity LMIs: analysis against exact norms, synthesis against a frequency sweep."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym import StateSpace
from lftgym.control import HinfStateFeedback, bounded_real_gamma, hinf_norm
from lftgym.errors import ConfigError, ShapeError, SynthesisError


def random_plant(seed: int, n: int = 4, nw: int = 2, nu: int = 1, unstable: bool = True) -> StateSpace:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    radius = np.abs(np.linalg.eigvals(A)).max()
    A *= (1.15 if unstable else 0.8) / radius
    B1, B2 = rng.normal(size=(n, nw)), rng.normal(size=(n, nu))
    C1 = np.vstack([np.eye(n)[:2], np.zeros((nu, n))])
    D11 = np.zeros((2 + nu, nw))
    D12 = np.vstack([np.zeros((2, nu)), np.eye(nu)])
    return StateSpace(A, np.hstack([B1, B2]), C1, np.hstack([D11, D12]), 0.1)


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
    sys = StateSpace(sys.A, sys.B, sys.C, sys.D, sys.dt)
    sweep, _ = hinf_norm(sys)
    gamma = bounded_real_gamma(sys)
    assert sweep <= gamma * (1 + 1e-9)
    assert gamma == pytest.approx(sweep, rel=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_state_feedback_certificate_holds(seed):
    plant = random_plant(seed)
    assert not StateSpace(plant.A, plant.B, plant.C, plant.D, plant.dt).is_stable()
    synth = HinfStateFeedback(gamma_margin=0.1).fit(plant, 1)
    cl = synth.closed_loop_
    assert np.allclose(cl.A, plant.A + plant.B[:, 2:] @ synth.K_)
    assert cl.is_stable()
    sweep, _ = hinf_norm(cl)
    assert sweep <= synth.gamma_ * (1 + 1e-9)
    assert synth.gamma_opt_ <= synth.gamma_ * (1 + 1e-6)
    assert synth.gamma_ <= 1.1 * synth.gamma_opt_ * (1 + 1e-4)
    # The optimal-level gain reaches the optimum (the sweep is within solver accuracy of it).
    opt = HinfStateFeedback(gamma_margin=0.0).fit(plant, 1)
    sweep_opt, _ = hinf_norm(opt.closed_loop_)
    assert sweep_opt == pytest.approx(opt.gamma_opt_, rel=1e-3)
    assert sweep_opt <= opt.gamma_ * (1 + 1e-9)


def test_pole_radius_constraint():
    plant = random_plant(5)
    synth = HinfStateFeedback(gamma_margin=0.1, pole_radius=0.6).fit(plant, 1)
    assert np.abs(synth.closed_loop_.poles).max() <= 0.6 + 1e-6
    assert hinf_norm(synth.closed_loop_)[0] <= synth.gamma_ * (1 + 1e-9)


def test_infeasible_synthesis_raises_with_status():
    # An unstable mode the control cannot reach: no stabilising state feedback exists.
    A = np.diag([1.2, 0.5])
    B = np.array([[1.0, 0.0], [0.0, 1.0]])    # w reaches both, u only the stable state
    plant = StateSpace(A, B, np.eye(2), np.zeros((2, 2)), 0.1)
    with pytest.raises(SynthesisError, match="status 'infeasible"):
        HinfStateFeedback().fit(plant, 1)


def test_bad_input():
    plant = random_plant(0)
    with pytest.raises(ShapeError, match="discrete"):
        HinfStateFeedback().fit(StateSpace(plant.A, plant.B, plant.C, plant.D), 1)
    with pytest.raises(ShapeError, match="n_control"):
        HinfStateFeedback().fit(plant, 3)
    with pytest.raises(ConfigError):
        HinfStateFeedback(pole_radius=1.5)
    with pytest.raises(ConfigError):
        HinfStateFeedback(gamma_margin=-1)
    with pytest.raises(ShapeError, match="unstable"):
        hinf_norm(StateSpace(plant.A, plant.B, plant.C, plant.D, plant.dt))
    with pytest.raises(ShapeError, match="not Schur stable"):
        bounded_real_gamma(StateSpace(plant.A, plant.B, plant.C, plant.D, plant.dt))
    with pytest.raises(SynthesisError, match="status 'infeasible"):
        bounded_real_gamma(StateSpace([[0.5]], [[1.0]], [[1.0]], [[0.0]], 1.0), gamma_max=1.0)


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
