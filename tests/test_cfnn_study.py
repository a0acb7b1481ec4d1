"""Tests of the CFNN study driver and of the reduced systems' LFTs (pipeline.cfnn.study, reduced)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lftgym import ConfigError
from pipeline.cfnn import PCAReduction, expand_lpv
from pipeline.cfnn.study import Case, format_table, rows_as_dicts, run_study, uas_case
from pipeline.lft import realize
from test_cfnn import random_lpv, selection


@pytest.fixture(scope="module")
def case() -> Case:
    lpv = random_lpv(3, 2, seed=21, density=0.8)
    z = np.random.default_rng(22).normal(size=(6, 250, 5))
    return Case("random", lpv, selection(3, 5), z, realize(lpv).size, 0.0)


def test_study_rows(case):
    rows = run_study(case, max_epochs=3, patience=3, seed=0)
    assert [r.m for r in rows] == [2, 1]
    for r in rows:
        pca = PCAReduction(m=r.m, seed=0).fit(case.lpv, case.W1, case.trajectories)
        assert r.pca_val_loss == pytest.approx(pca.val_loss_, rel=1e-12)
        # The reported Delta size is the realisation of M(V mu + mean) for PCA.
        assert r.pca_delta_size == realize(expand_lpv(case.lpv, pca.V_, pca.mean_)).size
        assert 0 < r.delta_size and r.val_loss > 0 and r.epochs == 3
        assert len(r.mu_bounds) == r.m and len(r.dmu_bound) == r.m
    text = format_table(case, rows)
    assert "PCA V_L" in text and len(text.splitlines()) == 4
    payload = json.loads(json.dumps(rows_as_dicts(rows)))
    assert {"m", "train_loss", "val_loss", "pca_val_loss", "delta_size", "seconds"} <= set(payload[0])
    with pytest.raises(ConfigError, match="ms="):
        run_study(case, m=1)


def test_reduced_lft_matches_reduced_lpv(case):
    pca = PCAReduction(m=2).fit(case.lpv, case.W1, case.trajectories)
    red = pca.reduce(trajectories=case.trajectories, realize=True)
    mu = np.random.default_rng(23).normal(size=(10, 2))
    expected = case.lpv.matrices(mu @ pca.V_.T + pca.mean_)
    np.testing.assert_allclose(red.lft.matrices(mu), expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    assert red.delta_size == red.lft.size
    # PCA's encoder is the projection: its mu reproduce the bounds it reports.
    mu_traj = (case.trajectories @ case.W1.T - pca.mean_) @ pca.V_
    np.testing.assert_allclose(red.mu_bounds[:, 0], mu_traj.min(axis=(0, 1)), rtol=1e-12)
    np.testing.assert_allclose(red.dmu_bound, np.abs(np.diff(mu_traj, axis=1)).max(axis=(0, 1)), rtol=1e-12)


def test_quick_uas_cfnn_is_never_worse_than_pca_at_any_m():
    # the flights of python -m pipeline.cfnn --quick (8 closed-loop flights of 30 s), 20 epochs: the
    # CFNN starts at the PCA reduction and keeps its best validation epoch, so at every m its
    # validation loss is at most PCA's (to rounding: the projection is computed in other products)
    case = uas_case(n_flights=8, duration=30.0, seed=0)
    rows = run_study(case, max_epochs=20, patience=8, seed=0, realize=False)
    assert [r.m for r in rows] == [5, 4, 3, 2, 1]
    for r in rows:
        assert r.val_loss <= r.pca_val_loss * (1 + 1e-9), (r.m, r.val_loss, r.pca_val_loss)
    # and the training improves on it somewhere (on the state relative to the path: by 32 % at m = 4,
    # the others kept at PCA's; the quick study's 5 epochs leave every m at PCA's loss)
    assert min(r.val_loss / r.pca_val_loss for r in rows) < 0.9
