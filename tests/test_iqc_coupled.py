"""Tests of pipeline.iqc.coupled (the full-block multiplier across SLTV blocks) and of the
parallel-pole basis of the rate-bounded SLTV multiplier (``SLTV.poles``)."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.errors import ConfigError
from pipeline.iqc import SLTV, analyze
from pipeline.iqc.coupled import CoupledSLTVMultiplier, couple
from pipeline.iqc.examples import random_lft
from pipeline.iqc.frozen import frozen_bound
from pipeline.iqc.multipliers import SLTVMultiplier

_BLOCKS = {"a": 2, "b": 1, "c": 1}


def _descriptions(rate):
    return {n: SLTV((-0.5, 1.0) if i == 0 else (-1.0, 1.0), rate=rate) for i, n in enumerate(_BLOCKS)}


@pytest.fixture(scope="module")
def lft():
    return random_lft(3, _BLOCKS, 1, 1, seed=4, contraction=0.9)


def _simulated_gain(lft, lo, hi, rate, seed=7, B=64, T=120) -> float:
    """Largest ||y|| / ||d|| of random admissible parameter trajectories and inputs."""
    rng = np.random.default_rng(seed)
    k = len(lo)
    nu = np.inf if rate is None else rate
    rho = np.empty((B, T, k))
    rho[:, 0] = rng.uniform(lo, hi, (B, k))
    for t in range(1, T):
        steps = np.sign(rng.uniform(-1, 1, (B, k))) * np.minimum(nu, hi - lo)    # bang-bang at the bound
        rho[:, t] = np.clip(rho[:, t - 1] + steps, lo, hi)
    u = rng.standard_normal((B, T, 1))
    x, y = np.zeros((B, lft.nx)), np.empty((B, T, lft.ny))
    for t in range(T):
        out = np.einsum("bij,bj->bi", lft.matrices(rho[:, t]), np.concatenate([x, u[:, t]], axis=1))
        x, y[:, t] = out[:, :lft.nx], out[:, lft.nx:]
    return float((np.linalg.norm(y, axis=(1, 2)) / np.linalg.norm(u, axis=(1, 2))).max())


@pytest.mark.parametrize("rate", [None, 0.2])
def test_coupling_is_valid_and_never_worse(lft, rate):
    plain = analyze(lft, _descriptions(rate))
    res = analyze(lft, _descriptions(rate), coupled=True)
    assert plain.verified and res.verified
    assert plain.multiplier == "per-block" and res.multiplier == "per-block + coupled:a,b,c"
    assert res.gamma <= plain.gamma * (1 + 1e-5)              # a superset of multipliers (solver accuracy)
    lo, hi = np.array([-0.5, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    assert res.gamma >= frozen_bound(lft, _descriptions(rate)).gamma
    assert res.gamma >= _simulated_gain(lft, lo, hi, rate)


def test_coupling_the_increments_is_valid_and_never_worse(lft):
    params = analyze(lft, _descriptions(0.2), coupled=True)
    res = analyze(lft, _descriptions(0.2), coupled=True, coupled_rates=True)
    assert res.verified and "coupled-rates:a,b,c" in res.multipliers
    assert res.gamma <= params.gamma * (1 + 1e-5)
    lo, hi = np.array([-0.5, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    assert res.gamma >= max(frozen_bound(lft, _descriptions(0.2)).gamma, _simulated_gain(lft, lo, hi, 0.2))


def test_coupling_improves_on_the_per_block_scalings(lft):
    # seed 4, arbitrary variation: 0.5952 per block, 0.5669 coupled (KYP, Clarabel)
    plain = analyze(lft, _descriptions(None))
    res = analyze(lft, _descriptions(None), coupled=True)
    assert res.gamma < 0.97 * plain.gamma
    found = res.multipliers["coupled:a,b,c"]
    Q, S, R = found["Q"], found["S"], found["R"]
    sizes = [2, 1, 1]
    for sig in np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).T.reshape(-1, 3):
        s = np.repeat(sig, sizes)
        V = Q + S * s[None, :] + (S * s[None, :]).T + (s[:, None] * R) * s[None, :]
        assert np.linalg.eigvalsh(V).min() >= 0.0                 # made exactly feasible
    assert np.linalg.eigvalsh(R[:2, :2]).max() <= 0.0 and R[2, 2] <= 0.0 and R[3, 3] <= 0.0


def test_couple_needs_two_blocks_of_positive_radius():
    one = SLTVMultiplier("a", SLTV((-1.0, 1.0)), np.arange(2), np.arange(2))
    flat = SLTVMultiplier("b", SLTV((0.5, 0.5)), np.arange(2, 3), np.arange(2, 3))
    assert couple([one, flat]) == [one, flat]
    two = SLTVMultiplier("c", SLTV((0.0, 2.0)), np.arange(3, 4), np.arange(3, 4))
    out = couple([one, flat, two])
    assert isinstance(out[-1], CoupledSLTVMultiplier) and out[-1].blocks == [one, two]
    assert out[-1].name == "coupled:a,c"
    assert len(couple([one, flat, two], groups=[["a", "b"], ["c"]])) == 3      # no group of two left
    with pytest.raises(ConfigError, match="not blocks"):
        couple([one, two], groups=[["a", "x"]])


def test_one_parallel_pole_is_the_chain_of_length_two(lft):
    chain = analyze(lft, {n: SLTV(d.bounds, rate=0.2, basis_length=2, pole=0.3) for n, d in
                          _descriptions(0.2).items()})
    parallel = analyze(lft, {n: SLTV(d.bounds, rate=0.2, poles=(0.3,)) for n, d in _descriptions(0.2).items()})
    assert parallel.gamma == pytest.approx(chain.gamma, rel=1e-5)   # the same basis (solver accuracy)


def test_more_poles_never_give_a_larger_gamma(lft):
    one = analyze(lft, {n: SLTV(d.bounds, rate=0.2, poles=(-0.5,)) for n, d in _descriptions(0.2).items()})
    two = analyze(lft, {n: SLTV(d.bounds, rate=0.2, poles=(-0.5, 0.6)) for n, d in _descriptions(0.2).items()})
    assert one.verified and two.verified
    assert two.gamma <= one.gamma * (1 + 1e-5)
    assert two.gamma >= frozen_bound(lft, _descriptions(0.2)).gamma
    lo, hi = np.array([-0.5, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
    assert two.gamma >= _simulated_gain(lft, lo, hi, 0.2)


def test_poles_are_checked():
    with pytest.raises(ConfigError, match="distinct"):
        SLTV((0.0, 1.0), rate=0.1, poles=(0.5, 0.5))
    with pytest.raises(ConfigError, match="inside the unit circle"):
        SLTV((0.0, 1.0), rate=0.1, poles=(1.5,))
    assert SLTV((0.0, 1.0), rate=0.1, poles=(0.1, 0.2)).length == 3


def test_interior_point_method_on_the_stacked_vertex_lmis_matches_clarabel(lft):
    # the IPM imposes the 8 vertex LMIs as one block (ipm.STACKED); Clarabel sees them one by one
    kyp = analyze(lft, _descriptions(0.2), coupled=True)
    freq = analyze(lft, _descriptions(0.2), method="frequency", solver="IPM", coupled=True)
    assert kyp.verified and freq.verified
    assert freq.gamma == pytest.approx(kyp.gamma, rel=2e-3)     # grid refinement and back-off


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_coupled_gamma_sits_between_the_frozen_bound_and_the_per_block_gamma(seed):
    # a family of small LFTs, rate-bounded blocks: frozen lower bound <= coupled <= per-block
    small = random_lft(3, _BLOCKS, 1, 1, seed=seed, contraction=0.8)
    plain = analyze(small, _descriptions(0.1))
    res = analyze(small, _descriptions(0.1), coupled=[["a", "b", "c"]])
    assert plain.verified and res.verified and res.coupling == ("coupled:a,b,c",)
    assert res.gamma <= plain.gamma * (1 + 1e-5)              # a superset of multipliers (solver accuracy)
    assert res.gamma >= frozen_bound(small, _descriptions(0.1)).gamma


def test_coupled_groups_and_settings_are_checked(lft):
    two = analyze(lft, _descriptions(0.2), coupled=[["a", "b"], ["c"]])
    assert two.coupling == ("coupled:a,b",) and "coupled:a,b" in two.summary()["multiplier"]
    for bad in ("a,b", [["a", 1]], 1, ["a", "b"]):
        with pytest.raises(ConfigError, match="coupled must be"):
            analyze(lft, _descriptions(0.2), coupled=bad)
    with pytest.raises(ConfigError, match="coupled_rates"):
        analyze(lft, _descriptions(0.2), coupled=True, coupled_rates="yes")
    with pytest.raises(ConfigError, match="not blocks"):
        analyze(lft, _descriptions(0.2), coupled=[["a", "x"]])
