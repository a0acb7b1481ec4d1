"""Run selection for CFNN data: spread threshold, discrepancy and grid orders, MD stopping."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import qmc

from lftgym.errors import ConfigError
from pipeline.coverage_data import default_min_spread, select_runs


def _runs():
    rng = np.random.default_rng(0)
    # Four runs, each filling one outer band of the unit square, and two clustered at the centre.
    quadrants = [np.column_stack([rng.uniform(lo, hi, 60), rng.uniform(0, 1, 60)])[:, order]
                 for lo, hi in ((0, 1 / 3), (2 / 3, 1)) for order in ((0, 1), (1, 0))]
    clustered = [0.5 + 0.02 * rng.normal(size=(60, 2)) for _ in range(2)]
    runs = quadrants + clustered
    spreads = np.array([np.sum((r - 0.5) ** 2) for r in runs])
    return runs, spreads


def test_rejects_low_spread_and_selects_the_quadrants():
    runs, spreads = _runs()
    sel = select_runs(runs, spreads, min_spread=1.0, method="discrepancy", patience=2)
    assert sel.rejected == (4, 5)
    assert sorted(sel.indices) == [0, 1, 2, 3]
    assert sel.occupied_cells == 8  # the bands cover the 3 x 3 grid but its centre cell
    # The recorded discrepancies (from per-run sums) are scipy's of the samples selected so far.
    for k, value in enumerate(sel.discrepancy, start=1):
        chosen = np.concatenate([runs[i] for i in sel.indices[:k]])
        assert value == pytest.approx(qmc.discrepancy(chosen, method="MD"), rel=1e-10)
    assert sel.discrepancy[-1] < sel.discrepancy[0]


def test_stops_when_discrepancy_stops_improving():
    runs, spreads = _runs()
    # A long run piled up in one corner has a large spread but makes the set less uniform: the
    # selection stops before it (and is cut back to the best discrepancy). Two opposite bands are
    # more uniform than three, so the greedy order needs a patience of 2 to reach all four.
    corner = np.random.default_rng(1).uniform(0.9, 1.0, (600, 2))
    runs, spreads = runs[:4] + [corner], np.r_[spreads[:4], np.sum((corner - 0.5) ** 2)]
    assert sorted(select_runs(runs, spreads, min_spread=1.0, method="discrepancy", patience=1).indices) == [1, 3]
    sel = select_runs(runs, spreads, min_spread=1.0, method="discrepancy", patience=2)
    assert sorted(sel.indices) == [0, 1, 2, 3]
    assert sel.discrepancy[-1] == min(sel.discrepancy)


def test_no_candidate_is_a_clear_error():
    runs, spreads = _runs()
    with pytest.raises(ConfigError, match="no run has a spread"):
        select_runs(runs, spreads, min_spread=1e9)


def test_grid_order_fills_empty_cells_first():
    runs, spreads = _runs()
    # One band (run 0) duplicated: it fills no new cell, so the grid order takes the other bands
    # first, and the copy (which leaves the cell counts less even) only after them.
    runs, spreads = runs[:4] + [runs[0].copy()], np.r_[spreads[:4], spreads[0]]
    sel = select_runs(runs, spreads, min_spread=1.0, method="grid", patience=5)
    assert sel.method == "grid" and sorted(sel.indices[:4]) == [0, 1, 2, 3]
    assert sel.occupied_cells == 8
    for k, value in enumerate(sel.discrepancy, start=1):     # the stopping rule's MD, exact
        chosen = np.concatenate([runs[i] for i in sel.indices[:k]])
        assert value == pytest.approx(qmc.discrepancy(chosen, method="MD"), rel=1e-10)
    assert sel.discrepancy[-1] == min(sel.discrepancy)


def test_md_on_every_stride_th_sample_beyond_md_samples():
    runs, spreads = _runs()
    sel = select_runs(runs, spreads, min_spread=1.0, method="discrepancy", patience=2, md_samples=100)
    assert sel.stride == 3                                   # 240 candidate samples, at most 100
    chosen = np.concatenate([runs[i][::3] for i in sel.indices[:2]])
    assert sel.discrepancy[1] == pytest.approx(qmc.discrepancy(chosen, method="MD"), rel=1e-10)


def test_default_threshold_is_the_spread_of_a_central_box():
    # V of a run of n samples uniform over [a, b] (one variable, width b - a): n (a^2 + ab + b^2) / (3 w^2)
    from pipeline.coverage_data import uniform_spread

    v_h = uniform_spread(np.array([-1.0, -3.0]), np.array([3.0, 1.0]), 200)
    sample = np.random.default_rng(2).uniform([-1.0, -3.0], [3.0, 1.0], (200000, 2)) / 4.0
    assert v_h == pytest.approx(200 * np.mean(np.sum(sample ** 2, axis=1)), rel=1e-2)
    assert default_min_spread(v_h, 0.25) == pytest.approx(v_h / 16)
    with pytest.raises(ConfigError, match="fraction"):
        default_min_spread(v_h, 1.5)
    with pytest.raises(ConfigError, match="method"):
        select_runs(*_runs(), min_spread=1.0, method="random")
