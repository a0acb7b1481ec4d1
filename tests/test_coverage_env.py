"""The Coverage env's manoeuvre signals (turn rate, lateral mirror) and its sample steps."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.envs import coverage
from lftgym.envs.coverage import Coverage, coverage_bounds
from lftgym.systems.uas import trim
from lftgym.systems.uas.closed_loop import ClosedLoop
from lftgym.systems.uas.envelope import default_envelope, flight_variables

SHORT = {"n_segments": 3, "segment_steps": 10}


def _recorded(monkeypatch, env, params):
    """The heading, wind and initial states the env hands to the closed loop."""
    calls, starts = [], []
    advance, initial = coverage.uas_advance, env.loop.initial_state

    def spy(loop, state, start, steps, **kw):
        calls.append(kw)
        return advance(loop, state, start, steps, **kw)

    def spy_initial(batch, x0=None):
        if x0 is not None:
            starts.append(np.array(x0))
        return initial(batch, x0) if x0 is not None else initial(batch)

    monkeypatch.setattr(coverage, "uas_advance", spy)
    monkeypatch.setattr(env.loop, "initial_state", spy_initial)
    env.evaluate(params)
    return calls, starts


def test_heading_is_the_integral_of_the_turn_rate_and_mirror_negates_the_lateral_part(monkeypatch):
    signals = {"x0_p": (-0.3, 0.3), "x0_q": (-0.2, 0.2), "wind_e": (-3.0, 3.0), "turn_rate": (-0.3, 0.3)}
    env = Coverage(signals=signals, **SHORT)
    params = np.random.default_rng(0).uniform(-1, 1, (2, env.param_dim))
    calls, starts = _recorded(monkeypatch, env, params)
    rate = env.signal_history(params)[:, :, env.signals.names.index("turn_rate")]
    heading = np.concatenate([c["heading"] for c in calls], axis=1)
    np.testing.assert_allclose(heading, env.loop.dt * np.cumsum(rate, axis=1), rtol=1e-12, atol=1e-15)
    mirror = Coverage(signals=signals, mirror=True, **SHORT)
    m_calls, m_starts = _recorded(monkeypatch, mirror, params)
    np.testing.assert_allclose(np.concatenate([c["heading"] for c in m_calls], axis=1), -heading, atol=1e-15)
    np.testing.assert_allclose(m_calls[0]["steady_wind"][:, 1], -calls[0]["steady_wind"][:, 1])
    np.testing.assert_allclose(m_starts[0][:, 0], -starts[0][:, 0])     # p negated
    np.testing.assert_allclose(m_starts[0][:, 1], starts[0][:, 1])      # q kept
    assert np.abs(starts[0][:, 0]).max() > 0


def test_default_boxes_follow_from_the_envelope():
    H, t = default_envelope(), trim(25.0)
    boxes = coverage_bounds(H, t)
    lo, hi = H.bounds()["theta"]
    assert boxes["fpa"] == pytest.approx((lo - t.x[7], hi - t.x[7]))
    # a coordinated turn at the turn-rate bound banks at H's smaller bank bound
    phi = np.arctan(boxes["turn_rate"][1] * 25.0 / 9.81)
    assert phi == pytest.approx(min(abs(b) for b in H.bounds()["phi"]))


def test_samples_carry_their_simulation_steps():
    """A run that starts outside H (p beyond its bound) keeps only its samples inside, with their steps."""
    loop = ClosedLoop()
    env = Coverage(signals={"x0_p": (-3.0, 3.0)}, interpolation="hold", **SHORT)
    _, infos = env.evaluate(np.array([[1.0]]), seed=2, return_info=True)
    x0 = np.zeros((1, 12))
    x0[0, 0] = 3.0
    flight = loop.simulate(x0_bar=x0, steady_wind=np.zeros((1, 3)), fpa_points=np.zeros((1, 1)),
                           heading_points=np.zeros((1, 1)), duration=30 * loop.dt, seed=2)
    inside = default_envelope().contains(flight_variables(loop, flight.x_bar, flight.u_bar))[0]
    assert not inside[0] and inside.any()
    np.testing.assert_array_equal(infos[0]["samples"]["step"], np.flatnonzero(inside))
    np.testing.assert_allclose(infos[0]["samples"]["x_bar"], flight.x_bar[0, inside])
