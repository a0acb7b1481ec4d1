"""Run selection for CFNN data: spread threshold, discrepancy order and stopping."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import qmc

from lftgym.errors import ConfigError
from pipeline.coverage_data import select_runs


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
    sel = select_runs(runs, spreads, min_spread=1.0, patience=2)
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
    assert sorted(select_runs(runs, spreads, min_spread=1.0, patience=1).indices) == [1, 3]
    sel = select_runs(runs, spreads, min_spread=1.0, patience=2)
    assert sorted(sel.indices) == [0, 1, 2, 3]
    assert sel.discrepancy[-1] == min(sel.discrepancy)


def test_no_candidate_is_a_clear_error():
    runs, spreads = _runs()
    with pytest.raises(ConfigError, match="no run has a spread"):
        select_runs(runs, spreads, min_spread=1e9)
