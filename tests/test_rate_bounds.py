"""Parameter and rate bounds for the IQC from coverage runs: increments only between samples that
are consecutive in the simulation (pipeline.coverage_data.sltv_bounds), the one function behind them
(ranges_and_increments) and the CFNN's bounds of mu by it."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.errors import ConfigError
from pipeline.cfnn import trajectory_bounds
from pipeline.coverage_data import CoverageData, ranges_and_increments, sltv_bounds


def _database(runs: list[np.ndarray], steps: list[np.ndarray]) -> CoverageData:
    return CoverageData(runs, steps, [np.zeros((len(r), 1)) for r in runs], np.ones(len(runs)), 1.0, None,
                        len(runs), "test")


def _leaves_and_reenters():
    """A run on a circle, (x, y) = (sin, cos)(0.05 k); its samples with x > 0.8 lie outside H and
    are removed (y turns from 0.6 to -0.6 while it is outside)."""
    k = np.arange(400)
    z = np.column_stack([np.sin(0.05 * k), np.cos(0.05 * k)])
    return z, z[:, 0] <= 0.8


def test_a_run_that_leaves_and_reenters_h_counts_only_consecutive_increments():
    z, inside = _leaves_and_reenters()
    assert np.any(np.diff(np.flatnonzero(inside)) > 1)          # it does leave and come back
    runs, steps = [z[inside]], [np.flatnonzero(inside)]
    bounds = sltv_bounds(_database(runs, steps), lambda v: v, ["x", "y"], 0.0)
    # Increments over pairs (k, k + 1) both inside H, from the full simulation.
    pairs = inside[1:] & inside[:-1]
    expected = np.abs(np.diff(z, axis=0))[pairs].max(axis=0)
    assert bounds["x"]["rate"] == pytest.approx(expected[0], rel=1e-12)
    assert bounds["y"]["rate"] == pytest.approx(expected[1], rel=1e-12)
    assert max(bounds["x"]["rate"], bounds["y"]["rate"]) <= 0.05 + 1e-12     # a step of 0.05 rad
    # Consecutive *stored* samples would span the removed stretches: y from 0.6 to -0.6.
    spanning = np.abs(np.diff(runs[0], axis=0)).max(axis=0)
    assert spanning[1] > 20 * bounds["y"]["rate"]
    # The range covers every value the parameters take in the stored samples.
    assert bounds["x"]["range"] == pytest.approx([z[inside, 0].min(), z[inside, 0].max()])
    assert bounds["y"]["range"] == pytest.approx([-1.0, 1.0], abs=1e-3)
    assert bounds["x"]["margin"] == 0.0


def test_margin_widens_range_and_rate_and_is_recorded():
    z, inside = _leaves_and_reenters()
    db = _database([z[inside]], [np.flatnonzero(inside)])
    plain = sltv_bounds(db, lambda v: v, ["x", "y"], 0.0)["x"]
    wide = sltv_bounds(db, lambda v: v, ["x", "y"], 0.1)["x"]
    width = plain["range"][1] - plain["range"][0]
    assert wide["range"] == pytest.approx([plain["range"][0] - 0.1 * width, plain["range"][1] + 0.1 * width])
    assert wide["rate"] == pytest.approx(1.1 * plain["rate"]) and wide["margin"] == 0.1


def test_rates_over_several_runs_and_no_consecutive_pair_is_an_error():
    a = np.array([[0.0], [1.0], [1.5], [9.0]])
    b = np.array([[5.0], [3.0]])
    # run a: steps 0, 1, 2 then 7 (gap); run b: steps 4, 5
    lower, upper, rate = ranges_and_increments([a, b], [np.array([0, 1, 2, 7]), np.array([4, 5])])
    np.testing.assert_allclose(rate, [2.0])
    assert (lower[0], upper[0]) == (0.0, 9.0)
    with pytest.raises(ConfigError, match="consecutive"):
        ranges_and_increments([a], [np.array([0, 2, 4, 6])])
    with pytest.raises(ConfigError, match="no coverage sample"):
        ranges_and_increments([a[:0]], [np.zeros(0, int)])


def test_no_increment_spans_two_runs_whose_steps_follow_on():
    """Run a ends at step 3 and run b starts at step 4: b's first sample does not follow a's last."""
    a = np.array([[0.0], [1.0], [1.5], [1.0]])
    b = np.array([[9.0], [8.0]])
    _, _, rate = ranges_and_increments([a, np.zeros((0, 1)), b], [np.arange(4), np.zeros(0, int), np.arange(4, 6)])
    np.testing.assert_allclose(rate, [1.0])                    # not |9 - 1| = 8


def test_the_cfnn_trajectory_bounds_are_the_ranges_and_increments_of_runs_without_gaps():
    mu = np.random.default_rng(3).normal(size=(5, 40, 2))
    bounds, rate = trajectory_bounds(mu)
    # min, max and the differences of the same pairs: exact operations, so equal to the last bit
    np.testing.assert_array_equal(bounds, np.stack([mu.min(axis=(0, 1)), mu.max(axis=(0, 1))], axis=1))
    np.testing.assert_array_equal(rate, np.abs(np.diff(mu, axis=1)).max(axis=(0, 1)))


def test_range_includes_the_operating_point():
    """Every falsification run starts at trim (z_bar = 0): the range covers the parameters there."""
    run = np.array([[1.0, -3.0], [1.5, -2.0], [2.0, -2.5]])
    bounds = sltv_bounds(_database([run], [np.arange(3)]), lambda v: v + np.array([0.0, 0.5]),
                                ["a", "b"], 0.0)
    assert bounds["a"]["range"] == [0.0, 2.0]
    assert bounds["b"]["range"] == [-2.5, 0.5]
    assert bounds["a"]["rate"] == 0.5 and bounds["b"]["rate"] == 1.0
