"""Tests of the UAS falsification environments: ErrorGain on the closed loop, and Coverage.

Short flights (3 segments of 10 samples, 0.6 s) keep them fast; the controller design is done
once per process (cached by the closed-loop module).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import lftgym  # noqa: F401  (registers the environments)
from lftgym.envs import ErrorGain
from lftgym.envs.coverage import Coverage
from lftgym.errors import ConfigError, ShapeError
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.statespace import zoh
from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
from lftgym.systems.uas.envelope import default_envelope, flight_variables
from lftgym.systems.uas.eom import eom

SHORT = dict(n_segments=3, segment_steps=10)
IDS = ["lftgym/ErrorGain-v0", "lftgym/Coverage-v0"]


@pytest.fixture(scope="module")
def loops():
    return ClosedLoop(), ClosedLoop(eom_step=linear_eom_step(), linear_subsystems=True)


@pytest.mark.parametrize("env_id", IDS)
def test_uas_envs_pass_the_checkers(env_id):
    env = gym.make(env_id, **SHORT)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)


@pytest.mark.parametrize("env_id", IDS)
def test_uas_rewards_telescope_and_agree_with_evaluate(env_id):
    env = gym.make(env_id, **SHORT)
    base = env.unwrapped
    params = np.random.default_rng(0).uniform(-1, 1, (2, base.param_dim))
    objectives = base.evaluate(params, seed=4)
    for row, objective in zip(params, objectives):
        env.reset(seed=4)
        total = 0.0
        for a in row.reshape(base.n_segments, base.action_dim):
            _, reward, terminated, _, info = env.step(a)
            total += reward
        assert terminated
        assert info["objective"] == pytest.approx(objective, rel=1e-9)
        assert total == pytest.approx(objective, rel=1e-9, abs=1e-12)
    assert objectives.min() >= 0 and objectives.max() > 0


def test_uas_error_gain_equals_an_independent_closed_loop_simulation(loops):
    # constant wind, no maneuver: the env's objective from ClosedLoop.simulate of both loops
    reference, model = loops
    env = ErrorGain(signals={"wind_n": (-3.0, 3.0), "wind_e": (-3.0, 3.0)}, **SHORT)
    params = np.array([[0.5, -1.0] * 3, [-0.2, 0.3] * 3])
    expected = []
    for wind in ([1.5, -3.0, 0.0], [-0.6, 0.9, 0.0]):   # batch 1: the same noise draws as the env
        ref, mod = (loop.simulate(steady_wind=np.array([wind]), fpa_points=np.zeros((1, 1)),
                                  heading_points=np.zeros((1, 1)), duration=30 * loop.dt, seed=9)
                    for loop in loops)
        expected.append(np.linalg.norm(ref.x_bar - mod.x_bar) / np.linalg.norm(ref.d))
    np.testing.assert_allclose(env.evaluate(params, seed=9), expected, rtol=1e-10)


def test_uas_error_gain_input_norm_is_bounded_below_by_the_turbulence():
    # well-posedness: d contains the fixed-intensity turbulence noise whatever is searched
    env = ErrorGain(**SHORT)
    _, infos = env.evaluate(np.zeros((1, env.param_dim)), seed=3, return_info=True)
    turbulence = np.random.default_rng(3).standard_normal((30, 3))
    assert infos[0]["input_norm"] >= np.linalg.norm(turbulence)


def test_uas_polylpv_nominal_model_equals_linear_model():
    loop = ClosedLoop()
    lin = linearize(eom(), loop.trim.x, loop.trim.u)
    Ad, Bd = zoh(lin.A, lin.B, loop.dt)
    M = np.hstack([Ad, Bd])
    lpv = PolyLPV(["q", "phi"], {(0, 0): M, (1, 0): np.zeros_like(M), (0, 1): np.zeros_like(M)}, nx=12, nu=6)
    params = np.random.default_rng(1).uniform(-1, 1, (2, 15))
    linear = ErrorGain(**SHORT).evaluate(params)
    poly = ErrorGain(model=lpv, **SHORT).evaluate(params)
    np.testing.assert_allclose(poly, linear, rtol=1e-10)
    assert np.all(linear > 0)


def test_coverage_objective_and_samples_from_an_independent_simulation(loops):
    loop = loops[0]
    env = Coverage(signals={"x0_q": (-0.2, 0.2), "x0_v": (-2.0, 2.0), "wind_e": (-3.0, 3.0)},
                   interpolation="hold", **SHORT)
    params = np.array([[1.0, -0.5, 0.4] * 3, [-0.6, 1.0, -1.0] * 3])
    values, infos = env.evaluate(params, seed=2, return_info=True)
    H = default_envelope()
    w2 = H.width[:9] ** 2
    n_inside = 0
    for i in range(2):     # batch 1: the same noise draws as the env
        x0 = np.zeros((1, 12))
        x0[0, 1], x0[0, 4] = 0.2 * params[i, 0], 2.0 * params[i, 1]
        wind = np.array([[0.0, 3.0 * params[i, 2], 0.0]])
        flight = loop.simulate(x0_bar=x0, steady_wind=wind, fpa_points=np.zeros((1, 1)),
                               heading_points=np.zeros((1, 1)), duration=30 * loop.dt, seed=2)
        inside = H.contains(flight_variables(loop, flight.x_bar, flight.u_bar))[0]
        x_in, u_in = flight.x_bar[0, inside], flight.u_bar[0, inside]
        assert values[i] == pytest.approx(np.sum(x_in[:, :9] ** 2 / w2), rel=1e-10)
        np.testing.assert_allclose(infos[i]["samples"]["x_bar"], x_in)
        np.testing.assert_allclose(infos[i]["samples"]["u_bar"], u_in)
        assert infos[i]["n_inside"] == inside.sum()
        n_inside += inside.sum()
    assert n_inside > 0


@pytest.mark.parametrize("env_id", IDS)
def test_uas_vector_env_matches_single(env_id):
    n_envs = 3
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **SHORT)
    venv.reset(seed=5)
    dim = venv.single_action_space.shape[0]
    actions = np.random.default_rng(2).uniform(-1, 1, (SHORT["n_segments"], n_envs, dim))
    total = np.zeros(n_envs)
    for a in actions:
        _, rewards, terminated, _, infos = venv.step(a)
        total += rewards
    expected = venv.unwrapped.evaluate(actions.transpose(1, 0, 2).reshape(n_envs, -1), seed=5)
    np.testing.assert_allclose(infos["objective"][terminated], expected[terminated], rtol=1e-10)
    np.testing.assert_allclose(total, expected, rtol=1e-9)
    if env_id == "lftgym/Coverage-v0":        # per-row in-envelope samples, as an object array
        assert infos["_samples"].all()
        for i, samples in enumerate(infos["samples"]):
            assert samples["x_bar"].shape == (infos["n_inside"][i], 12)


def test_uas_bad_configuration():
    with pytest.raises(ConfigError, match="unknown signal"):
        ErrorGain(signals={"gust": (0.0, 1.0)}, **SHORT)
    with pytest.raises(ConfigError, match="exceeds"):
        Coverage(signals={"wind_n": (2.0, -2.0)}, **SHORT)
    with pytest.raises(ConfigError, match="unknown initial state"):
        Coverage(initial_states=("alpha",), **SHORT)
    with pytest.raises(ShapeError, match="nx=12"):
        ErrorGain(model=PolyLPV(["p"], {(0,): np.zeros((2, 3))}, nx=2, nu=1), **SHORT)
