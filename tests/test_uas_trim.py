"""Trim of the Aerosonde: residual, consistency with the flight condition, errors, command line."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.errors import ConfigError, ShapeError, TrimError
from lftgym.systems.uas import (AEROSONDE, Actuators, air_data, eom_derivative, forces_moments,
                                format_trim, propeller, trim)
from lftgym.systems.uas.trim import main


@pytest.mark.parametrize("gamma_deg", [0.0, 5.0, -5.0])
def test_trim_residual_and_flight_condition(gamma_deg):
    gamma = np.radians(gamma_deg)
    t = trim(25.0, gamma)
    assert t.residual <= 1e-8
    # Recompute everything from the returned state and controls.
    force, moment = forces_moments(t.x, t.controls, np.zeros(3))
    np.testing.assert_allclose(np.concatenate([force, moment]), t.u, rtol=1e-12, atol=1e-12)
    deriv = eom_derivative(t.x, t.u)
    assert np.max(np.abs(deriv[:9])) <= 1e-8
    speed = np.linalg.norm(deriv[9:])
    assert speed == pytest.approx(25.0, rel=1e-12)
    assert -deriv[11] / speed == pytest.approx(np.sin(gamma), abs=1e-12)   # climb rate Va sin(gamma)
    va, alpha, beta = air_data(t.x, np.zeros(3))
    assert (va, alpha, beta) == pytest.approx((25.0, t.alpha, t.beta), rel=1e-12, abs=1e-14)
    assert t.x[6] == 0.0 and t.x[8] == 0.0 and np.all(t.x[:3] == 0.0) and np.all(t.x[9:] == 0.0)
    assert 0.0 < t.throttle < 1.0 and 0.0 < t.alpha < AEROSONDE.alpha0
    assert abs(t.beta) < 1e-3 and abs(t.aileron) < np.radians(1.0)    # only the propeller torque
    np.testing.assert_array_equal(t.controls, [t.elevator, t.aileron, t.rudder, t.throttle])


def test_climb_needs_more_throttle_and_aileron_balances_propeller_torque():
    level, climb = trim(25.0, 0.0), trim(25.0, np.radians(5.0))
    assert climb.throttle > level.throttle
    torque = propeller(25.0, level.throttle)[1]
    assert abs(torque) > 0.1
    p = AEROSONDE
    roll = 0.5 * p.rho * 25.0**2 * p.S_wing * p.b * (
        p.C_ell_beta * level.beta + p.C_ell_delta_a * level.aileron + p.C_ell_delta_r * level.rudder)
    assert roll == pytest.approx(torque, rel=1e-8)
    assert np.sign(level.aileron) == np.sign(torque)


@pytest.mark.parametrize("airspeed, what", [(5.0, "stall"), (10.0, "no trim found"),
                                            (80.0, "throttle")])
def test_no_trim_raises(airspeed, what):
    with pytest.raises(TrimError, match=f"airspeed {airspeed:g} m/s") as info:
        trim(airspeed)
    assert what in str(info.value)


def test_trim_respects_actuator_limits():
    narrow = Actuators(upper=(0.05, 0.05, 0.05, 1.0), lower=(-0.05, -0.05, -0.05, 0.0))
    with pytest.raises(TrimError, match="elevator"):
        trim(25.0, actuators=narrow)


@pytest.mark.parametrize("airspeed, gamma, error, what", [
    (-3.0, 0.0, ConfigError, "positive"), (25.0, 2.0, ConfigError, "90 deg"),
    ("fast", 0.0, ConfigError, "numbers"), (np.nan, 0.0, ShapeError, "NaN"),
    (np.array([25.0, 30.0]), 0.0, ShapeError, "airspeed must have 0 dimension"),
    (25.0, [0.0], ShapeError, "flight_path_angle must have 0 dimension")])
def test_bad_condition_raises(airspeed, gamma, error, what):
    with pytest.raises(error, match=what):
        trim(airspeed, gamma)


def test_format_and_command_line(capsys):
    text = format_trim(trim())
    assert "airspeed 25 m/s" in text and "throttle" in text
    main(["--airspeed", "25", "--gamma-deg", "5"])
    out = capsys.readouterr().out
    assert "flight-path angle 5 deg" in out and "elevator" in out
