"""Dryden turbulence (transfer functions, exact discretisation, variances), actuators and sensors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm, solve_continuous_lyapunov

from lftgym.errors import ConfigError
from lftgym.systems.uas import (AEROSONDE, DRYDEN_INTENSITIES, Actuators, DiscreteDryden,
                                SensorNoise, dryden_filter)


def test_dryden_transfer_functions_match_reference():
    va = 25.0
    par = DRYDEN_INTENSITIES["moderate"]
    sys = dryden_filter(va, "moderate")
    assert (sys.n, sys.nu, sys.ny) == (5, 3, 3)
    for omega in (0.0, 0.3, 2.0, 17.0):
        s = 1j * omega
        h = sys.C @ np.linalg.solve(s * np.eye(5) - sys.A, sys.B)
        h_u = par.sigma_u * np.sqrt(2 * va / (np.pi * par.L_u)) / (s + va / par.L_u)

        def second(sigma, length):
            a = va / length
            return sigma * np.sqrt(3 * va / (np.pi * length)) * (s + a / np.sqrt(3)) / (s + a) ** 2

        np.testing.assert_allclose(np.diag(h), [h_u, second(par.sigma_v, par.L_v),
                                                second(par.sigma_w, par.L_w)], rtol=1e-12)
        np.testing.assert_allclose(h - np.diag(np.diag(h)), 0.0, atol=1e-15)


@pytest.mark.parametrize("intensity", ["light", "moderate"])
@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_dryden_stationary_variance_is_sigma_squared(intensity, dt):
    sigmas = DRYDEN_INTENSITIES[intensity].sigmas
    d = DiscreteDryden(airspeed=25.0, dt=dt, intensity=intensity)
    discrete = np.diag(d.C @ d.stationary_covariance() @ d.C.T)
    np.testing.assert_allclose(discrete, sigmas**2, rtol=1e-9)
    c = d.continuous
    cont = solve_continuous_lyapunov(c.A, -np.pi * c.B @ c.B.T)
    np.testing.assert_allclose(np.diag(c.C @ cont @ c.C.T), sigmas**2, rtol=1e-9)


def test_dryden_discretisation_is_exact():
    dt = 0.05
    d = DiscreteDryden(airspeed=20.0, dt=dt, intensity="light")
    A, B = d.continuous.A, d.continuous.B
    np.testing.assert_allclose(d.Ad, expm(A * dt), rtol=1e-12, atol=1e-14)
    qd, _ = quad_vec(lambda s: expm(A * s) @ (np.pi * B @ B.T) @ expm(A.T * s), 0.0, dt, epsabs=1e-14)
    np.testing.assert_allclose(d.Bd_noise @ d.Bd_noise.T, qd, rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(np.triu(d.Bd_noise, 1), 0.0)


def test_dryden_sampled_gusts_have_the_stated_sigmas():
    d = DiscreteDryden(airspeed=25.0, dt=0.02, intensity="moderate")
    rng = np.random.default_rng(0)
    state = d.stationary_state(rng, (4000,))
    noise = rng.standard_normal((4000, 25, 5))
    gusts = d.simulate(noise, x0=state)
    assert gusts.shape == (4000, 25, 3)
    np.testing.assert_allclose(gusts.std(axis=(0, 1)), [2.12, 2.12, 1.4], rtol=0.05)
    np.testing.assert_allclose(gusts[:, 0], d.gust(state), rtol=1e-14)
    np.testing.assert_allclose(gusts[:, 1], d.gust(d.step(state, noise[:, 0])), rtol=1e-12)


def test_dryden_bad_settings():
    with pytest.raises(ConfigError, match="unknown turbulence intensity"):
        dryden_filter(25.0, "severe")
    with pytest.raises(ConfigError, match="airspeed"):
        dryden_filter(-1.0)
    with pytest.raises(ConfigError, match="sample time"):
        DiscreteDryden(airspeed=25.0, dt=0.0)


def test_actuator_unsaturated_lag_is_exact_and_matches_linear_model():
    act = Actuators()
    dt, steps = 0.01, 30
    command = np.array([0.01, -0.01, 0.005, 0.6])          # small: no rate or position limit
    start = np.array([0.0, 0.0, 0.0, 0.58])
    pos = start.copy()
    for _ in range(steps):
        pos = act.step(pos, command, dt)
    expected = command + (start - command) * np.exp(-steps * dt / act.time_constants)
    np.testing.assert_allclose(pos, expected, rtol=1e-12, atol=1e-15)
    lin = act.linear(dt)
    x, _ = lin.simulate(np.tile(command, (steps, 1)), x0=start)
    np.testing.assert_allclose(x[-1], pos, rtol=1e-12)
    cont = act.linear(None)
    np.testing.assert_allclose(cont.poles.real, -1.0 / act.time_constants)


def test_actuator_rate_and_position_limits():
    act = Actuators()
    dt = 0.02
    big = np.array([[0.4, -0.4, 0.4, 1.0]])
    pos = act.step(np.array([[0.0, 0.0, 0.0, 0.0]]), big, dt)
    np.testing.assert_allclose(pos, [act.rate_limits * dt * [1, -1, 1, 1]], rtol=1e-15)
    pos = np.zeros((1, 4))
    for _ in range(200):
        pos = act.step(pos, np.array([[1.0, -1.0, 0.2, 3.0]]), dt)
        assert np.all(pos >= act.lower) and np.all(pos <= act.upper)
    np.testing.assert_allclose(pos[0], [act.upper[0], act.lower[1], 0.2, 1.0], atol=1e-12)


def test_actuator_bad_settings():
    with pytest.raises(ConfigError, match="below the upper"):
        Actuators(lower=(0.1, -0.4, -0.4, 0.0), upper=(0.0, 0.4, 0.4, 1.0))
    with pytest.raises(ConfigError, match="4 finite numbers"):
        Actuators(time_constants=(0.05, 0.05))
    with pytest.raises(ConfigError, match="positive"):
        Actuators(rate_limits=(1.0, 1.0, 0.0, 1.0))


def test_sensor_noise_scales():
    noise = SensorNoise()
    std = noise.std(["p", "ax", "pn", "pe", "h", "Va"], airspeed=25.0)
    np.testing.assert_allclose(std, [np.radians(0.13), 0.0025 * 9.81, 0.01, 0.01, 0.03,
                                     2.0 / (AEROSONDE.rho * 25.0)], rtol=1e-14)
    with pytest.raises(ConfigError, match="unknown sensor channel"):
        noise.std(["baro"])
