"""Exact gradients and adjoints through the ErrorGain simulators (lftgym.envs.gradients)."""

from __future__ import annotations

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

from agents.problems import lti_pair
from lftgym.envs import ErrorGain, LTIPair, lti_error_gain
from lftgym.envs.gradients import (check_gradients, evaluate_gradient, gradient_cost, is_linear,
                                   parametrisation_gram, params_transpose, simulate)
from lftgym.errors import ConfigError
from lftgym.linearize import linearize
from lftgym.polylpv import PolyLPV
from lftgym.systems import pendulum


class OffsetPair(LTIPair):
    """An LTI pair with a run constant and an interpolated signal that starts away from 0."""

    constant_signals = ("d1",)
    initial_values = {"d0": 0.3}


def _lpv_env():
    """Pendulum against a quasi-LPV model scheduled on its own theta (complex step through
    PolyLPV.step and the scheduling)."""
    small = pendulum()
    lin = linearize(small.system, small.x0, small.u0).discretize(0.05)
    nominal = np.block([[lin.A, lin.B], [lin.C, lin.D]])
    slope = np.zeros_like(nominal)
    slope[1, 0] = -0.05
    lpv = PolyLPV(["theta"], {(0,): nominal, (2,): slope}, nx=2, nu=1)
    return ErrorGain(pair="small", system=small, model=lpv, n_segments=3, segment_steps=4)


def _make(kind):
    ref, mod = lti_pair()
    if kind == "lti":
        return lti_error_gain(ref, mod, 4, 5)
    if kind == "lti-linear":
        return ErrorGain(pair="lti", reference=ref, model=mod, n_segments=3, segment_steps=6, points=2,
                         interpolation="linear")
    if kind == "lti-offset":
        return ErrorGain(pair=OffsetPair(ref, mod), n_segments=3, segment_steps=4, points=2,
                         interpolation="linear", signals={"d0": (-1.0, 2.0), "d1": (-0.5, 0.5)})
    if kind == "pendulum":
        return ErrorGain(pair="small", system="pendulum", n_segments=4, segment_steps=5)
    if kind == "duffing-linear":
        return ErrorGain(pair="small", system="duffing", n_segments=3, segment_steps=6, points=3,
                         interpolation="linear")
    return _lpv_env()


KINDS = ["lti", "lti-linear", "lti-offset", "pendulum", "duffing-linear", "pendulum-lpv"]


def _central_differences(env, p, h=1e-6):
    steps = h * np.eye(p.size)
    return (env.evaluate(p + steps) - env.evaluate(p - steps)) / (2 * h)


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_matches_central_differences(kind):
    env = _make(kind)
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.95, 0.95, (3, env.param_dim))
    objectives, gradients = evaluate_gradient(env, p)
    np.testing.assert_allclose(objectives, env.evaluate(p), rtol=1e-12)
    assert gradients.shape == p.shape
    for row, grad in zip(p, gradients):
        fd = _central_differences(env, row)
        assert np.max(np.abs(grad - fd)) <= 1e-6 * np.max(np.abs(fd))


@pytest.mark.parametrize("kind", ["lti", "lti-linear", "lti-offset", "duffing-linear"])
def test_params_transpose_is_the_adjoint_of_the_parametrisation(kind):
    """<S(p + v) - S(p), w> = <v, S'(p)^T w> exactly where S is affine (no bound crossed)."""
    env = _make(kind)
    rng = np.random.default_rng(2)
    p = rng.uniform(-0.9, 0.9, (2, env.param_dim))
    v = rng.uniform(-0.05, 0.05, p.shape)
    w = rng.standard_normal((2, env.horizon, env.signals.n_signals))
    lhs = np.sum((env.signal_history(p + v) - env.signal_history(p)) * w, axis=(1, 2))
    rhs = np.sum(v * params_transpose(env, p, w), axis=1)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-10)
    # outside the box the signal is clipped: no slope there
    out = p.copy()
    out[:, 0] = 1.5
    assert np.all(params_transpose(env, out, w)[:, 0] == 0.0)


def test_lti_gradient_equals_the_closed_form():
    """J = ||F p|| / ||L p||: grad J = F^T F p / (||F p|| ||L p||) - J L^T L p / ||L p||^2, with F
    and L from an independent simulation of the error system (as in exact_gain)."""
    env = _make("lti-linear")
    P = env.param_dim
    columns = env.full_signals(env.signal_history(np.eye(P)))
    _, dy = env.pair.error_system().simulate(columns)
    L, F = columns.reshape(P, -1).T, dy.reshape(P, -1).T
    p = np.random.default_rng(3).uniform(-1, 1, (4, P))
    objectives, gradients = evaluate_gradient(env, p)
    for row, obj, grad in zip(p, objectives, gradients):
        e, n = np.linalg.norm(F @ row), np.linalg.norm(L @ row)
        assert obj == pytest.approx(e / n, rel=1e-12)
        expected = F.T @ (F @ row) / (e * n) - (e / n) * L.T @ (L @ row) / n**2
        np.testing.assert_allclose(grad, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
    assert is_linear(env) and not is_linear(_make("lti-offset"))
    np.testing.assert_allclose(parametrisation_gram(env), L.T @ L, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["lti", "pendulum", "pendulum-lpv"])
def test_pair_adjoint_is_the_transpose_of_the_linearisation(kind):
    env = _make(kind)
    pair, rng = env.pair, np.random.default_rng(4)
    d = rng.uniform(-2, 2, (2, 40, len(pair.signal_names)))
    traj = pair.simulate(d)
    w = rng.standard_normal(traj.dy.shape)
    v = rng.standard_normal(d.shape)
    h = 1e-5
    jvp = (pair.simulate(d + h * v).dy - pair.simulate(d - h * v).dy) / (2 * h)
    lhs, rhs = np.sum(jvp * w, axis=(1, 2)), np.sum(v * pair.adjoint(traj, w), axis=(1, 2))
    assert np.all(np.abs(lhs) > 1e-3)       # the nonlinearity is exercised, not rounding
    np.testing.assert_allclose(lhs, rhs, rtol=1e-7)
    if kind == "lti":   # linear: the transpose of the block-Toeplitz matrix, to rounding
        np.testing.assert_allclose(jvp.sum(), pair.simulate(v).dy.sum(), rtol=1e-8)


def test_diverged_rows_keep_the_env_value_and_have_no_gradient():
    A = np.array([[1.6]])
    pair = LTIPair((A, np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1))),
                   (np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1))),
                   divergence_bound=50.0)
    env = ErrorGain(pair=pair, n_segments=4, segment_steps=3)
    p = np.array([[1.0, 0.0, 0.0, 0.0], [1e-4, 0.0, 0.0, 0.0]])
    objectives, gradients = evaluate_gradient(env, p)
    np.testing.assert_allclose(objectives, env.evaluate(p), rtol=1e-12)
    traj = simulate(env, p)
    assert traj.diverged.tolist() == [True, False]
    assert np.all(gradients[0] == 0.0) and np.any(gradients[1] != 0.0)


class NoAdjointPair(LTIPair):
    """A pair that declares no adjoint (as the UAS pair does today)."""

    gradient_cost = None


def test_envs_without_an_adjoint_are_refused_in_one_line():
    ref, mod = lti_pair()
    for env in (QuadraticEnv(), ErrorGain(pair=NoAdjointPair(ref, mod), n_segments=2, segment_steps=3)):
        with pytest.raises(ConfigError, match="no exact gradient") as info:
            evaluate_gradient(env, np.zeros(env.param_dim))
        assert "\n" not in str(info.value)
    assert gradient_cost(_make("lti")) == 2 and gradient_cost(_make("pendulum")) == 7
    assert check_gradients(_make("pendulum")).pair.linear is False


@pytest.fixture(scope="module")
def uas_envs():
    """Short UAS envs whose box is 10 times the default, so that a random input leaves H (by 0.46
    half-widths and more; 5 times left by 0.03 with one controller: a knife edge)."""
    short = {"n_segments": 3, "segment_steps": 10}
    bounds = ErrorGain(pair="uas", **short).pair.default_bounds
    wide = {n: (10.0 * lo, 10.0 * hi) for n, (lo, hi) in bounds.items()}
    return {kind: ErrorGain(pair="uas", kind=kind, signals=wide, **short) for kind in ("iqc", "gain")}


@pytest.mark.parametrize("kind", ["iqc", "gain"])
def test_uas_gradient_matches_central_differences_and_the_env(kind, uas_envs):
    """Through saturations, angle wrapping and the nonlinear EOM, with the envelope as a
    constraint: the first row leaves H (its objective and gradient are those of its prefix)."""
    env = uas_envs[kind]
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2, env.param_dim)) * np.array([[1.0], [0.1]])
    traj = simulate(env, p)
    objectives, gradients = evaluate_gradient(env, p)
    for i in range(2):        # one row at a time: the env's batched evaluate is checked elsewhere
        value, (info,) = env.evaluate(p[i], return_info=True)
        assert objectives[i] == pytest.approx(value[0], rel=1e-10)
        assert traj.ended[i] == (info["invalid"] is not None)
        idx = rng.choice(env.param_dim, 5, replace=False)
        steps = np.zeros((5, env.param_dim))
        steps[np.arange(5), idx] = 1e-6
        fd = (env.evaluate(p[i] + steps) - env.evaluate(p[i] - steps)) / 2e-6
        assert np.max(np.abs(gradients[i, idx] - fd)) <= 1e-5 * np.max(np.abs(fd))
    assert traj.ended.tolist() == [True, False]
