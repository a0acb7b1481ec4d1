"""The validation layer of what a user hands in (lftgym._checks): the environments' constructors,
the LTI and LFT types and the envelope refuse bad values with the project's exceptions, each with
a message that names the argument and what to pass."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lftgym.envs  # noqa: F401  (registers the environments)
from lftgym import LFT, ConfigError, Envelope, EnvelopeError, ShapeError, StateSpace
from lftgym._checks import check_choice, check_integer, check_keywords, check_number, check_seed
from lftgym.envs import ErrorGain

A, B, C, D = np.diag([0.9, 0.5]), np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1))
LTI = {"pair": "lti", "reference": (A, B, C, D), "model": (0.8 * A, B, C, D)}


@pytest.mark.parametrize("value", [1.5, float("nan"), "3", True, None, 2.0])
def test_an_integer_setting_refuses_what_is_not_an_integer(value):
    with pytest.raises(ConfigError, match="n must be an integer"):
        check_integer(value, "n", low=1)


def test_integer_and_number_ranges_and_finite_numbers():
    assert check_integer(np.int64(3), "n", low=1) == 3 and isinstance(check_integer(np.int64(3), "n"), int)
    with pytest.raises(ConfigError, match=r"n must be an integer in \[1, 5\], got 7"):
        check_integer(7, "n", low=1, high=5)
    assert check_number(2, "x", low=0.0, open_low=True) == 2.0
    for bad, words in ((0.0, r"lie in \(0, inf\)"), (float("nan"), "finite"), (float("inf"), "finite"),
                       (1 + 2j, "real number"), ("1", "real number"), (False, "real number")):
        with pytest.raises(ConfigError, match=words):
            check_number(bad, "x", low=0.0, open_low=True)


@pytest.mark.parametrize("value", [-1, 1.5, "x", True, 2**63])
def test_a_seed_is_none_or_a_non_negative_integer(value):
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        check_seed(value)
    assert check_seed(None) is None and check_seed(2**63 - 1) == 2**63 - 1


def test_choices_and_keywords():
    assert check_choice("hold", "interpolation", ("hold", "linear")) == "hold"
    for bad in ("big", 1, np.zeros(2)):
        with pytest.raises(ConfigError, match="interpolation must be one of 'hold', 'linear'"):
            check_choice(bad, "interpolation", ("hold", "linear"))

    def f(*, a, b=1):
        return a + b

    check_keywords(f, {"a": 1}, "f")
    with pytest.raises(ConfigError, match=r"unknown keyword argument\(s\) 'c' for f; it takes a, b"):
        check_keywords(f, {"a": 1, "c": 2}, "f")


# ---------------------------------------------------------------------------------- environments
@pytest.mark.parametrize("kwargs, error, words", [
    ({**LTI, "n_segments": float("nan")}, ConfigError, "n_segments must be an integer, got float nan"),
    ({**LTI, "n_segments": 1.5}, ConfigError, "n_segments must be an integer, got float 1.5"),
    ({**LTI, "segment_steps": 0}, ConfigError, "segment_steps must be an integer in [1, inf)"),
    ({**LTI, "points": 2.0}, ConfigError, "points must be an integer"),
    ({**LTI, "interpolation": "cubic"}, ConfigError, "interpolation must be one of 'hold', 'linear'"),
    ({**LTI, "noise_seed": -1}, ConfigError, "noise_seed must be a non-negative integer"),
    ({**LTI, "noise_seed": "x"}, ConfigError, "noise_seed must be a non-negative integer"),
    ({**LTI, "signals": "d0"}, ConfigError, "signals must be a mapping name -> (lower, upper)"),
    ({**LTI, "signals": {"d0": ("a", 1.0)}}, ConfigError, "the lower bound of signal 'd0' must be a real number"),
    ({**LTI, "signals": {"d0": (0.0, float("inf"))}}, ConfigError, "signal 'd0' must be a finite number"),
    ({**LTI, "reference": ("a", "b", "c", "d")}, ConfigError, "A must be an array of real numbers, got str 'a'"),
    ({**LTI, "reference": (A + 1e-3j * A, B, C, D)}, ConfigError, "A has complex entries"),
    ({**LTI, "model": (A, B, C, [[np.nan]])}, ShapeError, "D contains 1 NaN"),
    ({**LTI, "foo": 1}, ConfigError, "unknown keyword argument(s) 'foo' for the 'lti' pair; it takes reference"),
    ({"pair": "small", "foo": 1}, ConfigError, "unknown keyword argument(s) 'foo' for the 'small' pair"),
    ({"kind": "iqc", "foo": 1}, ConfigError, "unknown keyword argument(s) 'foo' for the 'uas' pair"),
    ({"kind": "iqc", "envelope": "big"}, ConfigError, "envelope must be an lftgym.Envelope"),
    ({"kind": "iqc", "scheduling_bounds": ([0.0], [1j])}, ConfigError, "scheduling_bounds[1] has complex entries"),
    ({"kind": "iqc", "scheduling_bounds": "ab"}, ConfigError, "scheduling_bounds must be a (lower, upper) pair"),
    ({"pair": "quadrotor"}, ConfigError, "unknown pair 'quadrotor'"),
])
def test_error_gain_constructor_refuses_bad_arguments(kwargs, error, words):
    with pytest.raises(error) as caught:
        gym.make("lftgym/ErrorGain-v0", **kwargs)
    assert words in str(caught.value)


@pytest.mark.parametrize("kwargs, words", [
    ({"envelope": "big"}, "envelope must be an lftgym.Envelope over UAS states and inputs"),
    ({"n_segments": float("nan")}, "n_segments must be an integer, got float nan"),
    ({"foo": 1}, "unknown keyword argument(s) 'foo' for Coverage (lftgym.envs); it takes n_segments"),
    ({"initial_states": "p"}, "initial_states must be a list of names, got str 'p'; write ['p']"),
    ({"initial_fraction": 2.0}, "initial_fraction must lie in [0, 1], got 2"),
    ({"airspeed": float("nan")}, "airspeed must be a finite number"),
    ({"dt": 0.0}, "dt must lie in (0, inf)"),
    ({"mirror": "yes"}, "mirror must be True or False"),
])
def test_coverage_constructor_refuses_bad_arguments(kwargs, words):
    # each is refused before the closed loop (its trim and controller) is built
    with pytest.raises(ConfigError) as caught:
        gym.make("lftgym/Coverage-v0", **kwargs)
    assert words in str(caught.value)


def test_unknown_keyword_of_a_direct_construction_and_of_the_vector_env():
    with pytest.raises(ConfigError, match="'foo' for Coverage"):
        lftgym.envs.Coverage(foo=1)
    with pytest.raises(ConfigError, match="'foo' for the 'lti' pair"):
        gym.make_vec("lftgym/ErrorGain-v0", num_envs=2, vectorization_mode="vector_entry_point", **LTI, foo=1)


def test_reset_and_evaluate_refuse_a_bad_seed_and_keep_good_ones():
    env = ErrorGain(**LTI, n_segments=2, segment_steps=2)
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        env.reset(seed=-1)
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        env.evaluate(np.zeros(env.param_dim), seed=1.5)
    obs, _ = env.reset(seed=3)
    assert env.noise_seed == 3 and obs.shape == env.observation_space.shape


# ---------------------------------------------------------------------------------- LTI, LFT, H
def test_state_space_refuses_complex_matrices_and_a_bad_sample_time():
    with pytest.raises(ConfigError, match="B has complex entries"):
        StateSpace(A, B.astype(complex), C, D)
    with pytest.raises(ConfigError, match="C has complex entries"):
        StateSpace(A, B, C * (1 + 0j), D, 0.1)        # complex dtype, even with zero imaginary parts
    for dt, words in ((0.0, r"lie in \(0, inf\)"), (float("nan"), "finite"), ("0.1", "real number")):
        with pytest.raises(ConfigError, match=words):
            StateSpace(A, B, C, D, dt)
    assert StateSpace(A, B, C, D, 1).dt == 1.0


def test_lft_refuses_complex_data_and_non_integer_sizes():
    G = np.zeros((2 + 1 + 1, 2 + 1 + 1))
    assert LFT(G, nx=2, blocks={"a": 1}, nu=1, ny=1).size == 1
    with pytest.raises(ConfigError, match="G has complex entries"):
        LFT(G + 1j, nx=2, blocks={"a": 1}, nu=1, ny=1)
    with pytest.raises(ConfigError, match="nx must be an integer, got float 2.0"):
        LFT(G, nx=2.0, blocks={"a": 1}, nu=1, ny=1)
    with pytest.raises(ConfigError, match="the size of block 'a' must be an integer"):
        LFT(G, nx=2, blocks={"a": 1.5}, nu=1, ny=1)
    with pytest.raises(ShapeError, match="blocks must map"):
        LFT(G, nx=2, blocks=[1], nu=1, ny=1)


@pytest.mark.parametrize("bounds, words", [
    ("big", "built from a mapping"),
    ({"x": "ab"}, "must be a (lower, upper) pair"),
    ({"x": ("a", 1.0)}, "the lower bound of 'x' must be a real number"),
    ({"x": (0.0, 1j)}, "the upper bound of 'x' must be a real number"),
    ({"x": (0.0, float("nan"))}, "must be a finite number"),
])
def test_envelope_refuses_bad_bounds(bounds, words):
    with pytest.raises(EnvelopeError) as caught:
        Envelope(bounds)
    assert words in str(caught.value)
