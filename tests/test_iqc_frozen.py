"""Tests of pipeline.iqc.frozen: exact frozen bounds, instability, band-white signals, and every
verified gamma of pipeline.iqc.analyze at or above the frozen bound on a family of small LFTs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import quad

from lftgym import LFT
from lftgym.errors import ConfigError
from pipeline.iqc import SLTV, BandedWhite, L2Gain, NormBounded, analyze
from pipeline.iqc.examples import random_lft
from pipeline.iqc.frozen import band_rms, frozen_bound
from pipeline.iqc.hinf import frozen, sigma_max


def _pole_and_gain() -> LFT:
    """``x(k+1) = a x + d``, ``y = (1 + b) x``: ``||G||_inf = |1 + b| / (1 - |a|)``."""
    # columns [x, theta_a, theta_b, d]; rows [x+, phi_a, phi_b, y]
    G = np.array([[0.0, 1.0, 0.0, 1.0],
                  [1.0, 0.0, 0.0, 0.0],
                  [1.0, 0.0, 0.0, 0.0],
                  [1.0, 0.0, 1.0, 0.0]])
    return LFT(G, 1, {"a": 1, "b": 1}, 1, 1, dt=1.0)


def _quadratic_gain() -> LFT:
    """``x(k+1) = 0.5 x + d``, ``y = (1 + rho - rho^2) x``: ``||G||_inf = 2 |1 + rho - rho^2|``.

    rho enters twice (a block of size 2: ``theta_1 = rho x``, ``theta_2 = rho theta_1``), so the
    gain peaks inside the box, at rho = 1/2 (2.5), where no corner or grid point of [-1, 1] lies
    but for the centre's first step of the pattern search.
    """
    # columns [x, theta_1, theta_2, d]; rows [x+, phi_1, phi_2, y]
    G = np.array([[0.5, 0.0, 0.0, 1.0],
                  [1.0, 0.0, 0.0, 0.0],
                  [0.0, 1.0, 0.0, 0.0],
                  [1.0, 1.0, -1.0, 0.0]])
    return LFT(G, 1, {"rho": 2}, 1, 1, dt=1.0)


def test_worst_corner_is_the_exact_norm():
    fb = frozen_bound(_pole_and_gain(), {"a": SLTV((-0.5, 0.8), rate=0.1), "b": SLTV((-0.5, 0.3))})
    assert fb.stable and fb.found_by == "corner"
    assert fb.point == pytest.approx({"a": 0.8, "b": 0.3}, abs=1e-15)
    assert fb.gamma == pytest.approx(1.3 / 0.2, rel=1e-9)       # the peak at w = 0, a grid point
    assert fb.frequency == pytest.approx(0.0, abs=1e-9)


def test_interior_maximum_is_found_by_the_local_search():
    lft = _quadratic_gain()
    fb = frozen_bound(lft, {"rho": SLTV((-1.0, 1.0))})
    assert fb.found_by == "local search"
    assert fb.point["rho"] == pytest.approx(0.5, abs=1e-12)
    assert fb.gamma == pytest.approx(2.5, rel=1e-9)
    without = frozen_bound(lft, {"rho": SLTV((-1.0, 1.0))}, local_search=False)
    assert without.gamma == pytest.approx(2.0, rel=1e-9)        # every grid point gives 2


def test_unstable_frozen_point_is_reported():
    fb = frozen_bound(_pole_and_gain(), {"a": SLTV((-0.5, 1.2)), "b": SLTV((0.0, 0.0))})
    assert not fb.stable and fb.gamma == math.inf and fb.n_unstable >= 1
    assert fb.point["a"] == 1.2 and fb.spectral_radius == pytest.approx(1.2, rel=1e-12)
    assert fb.ratio(3.0) is None


def test_norm_bounded_blocks_are_held_at_zero():
    # Delta_E in parallel with the gain: y = (1 + b) x + E d, E at 0 gives the SLTV bound alone
    lft = _pole_and_gain()
    G = np.zeros((5, 5))
    G[np.ix_([0, 1, 2, 4], [0, 1, 2, 4])] = lft.G
    G[3, 4], G[4, 3] = 1.0, 1.0                                   # phi_E = d, y += theta_E
    with_e = LFT(G, 1, {"a": 1, "b": 1, "E": 1}, 1, 1, dt=1.0)
    fb = frozen_bound(with_e, {"a": SLTV((-0.5, 0.8)), "b": SLTV((-0.5, 0.3)), "E": NormBounded(0.7)})
    assert fb.point["E"] == 0.0 and fb.gamma == pytest.approx(6.5, rel=1e-9)


def test_band_white_channel_gives_the_band_rms():
    # x(k+1) = 0.9 x + d, y = x: H-inf 10 at w = 0; white on [-omega, omega] only the band rms
    lft = LFT(np.array([[0.9, 1.0], [1.0, 0.0]]), 1, {}, 1, 1, dt=1.0)
    omega = 2 * np.pi / 3
    rms = math.sqrt(quad(lambda t: 1 / abs(np.exp(1j * t) - 0.9) ** 2, 0, omega, limit=200)[0] / omega)
    assert band_rms(frozen(lft, np.zeros(0)), [0], omega)[0] == pytest.approx(rms, rel=1e-6)   # quadrature
    signal = [BandedWhite(channels=[0], omega=omega)]
    fb = frozen_bound(lft, {}, signals=signal)
    assert fb.gamma == pytest.approx(rms, rel=1e-6)
    assert frozen_bound(lft, {}).gamma == pytest.approx(10.0, rel=1e-9)
    res = analyze(lft, {}, signals=signal, method="frequency", solver="IPM")
    assert res.verified and fb.gamma <= res.gamma


def _dense_worst(lft: LFT, lo, hi, levels: int = 5) -> float:
    """Worst frozen norm over a finer grid by a dense sweep (no code shared with frozen_bound's search)."""
    w = np.linspace(0.0, np.pi, 4001)
    best = 0.0
    for rho in itertools.product(*(np.linspace(a, b, levels) for a, b in zip(lo, hi))):
        best = max(best, float(sigma_max(frozen(lft, rho), w).max()))
    return best


_FAMILY = [(3, {"a": 2, "b": 1, "c": 1}), (1, {"a": 1, "b": 2}), (2, {"a": 2, "b": 1, "c": 1}),
           (5, {"a": 1, "b": 2})]


@pytest.mark.parametrize("seed,blocks", _FAMILY)
def test_verified_gammas_lie_above_the_frozen_bound(seed, blocks):
    lft = random_lft(3, blocks, 1, 1, seed=seed, contraction=0.9)
    bounds = {n: (-0.5, 1.0) if i == 0 else (-1.0, 1.0) for i, n in enumerate(blocks)}
    fb = frozen_bound(lft, {n: SLTV(b) for n, b in bounds.items()})
    assert fb.stable
    # the search found the worst point of a finer grid (a sweep of its own), up to the sweeps' rounding
    dense = _dense_worst(lft, *zip(*bounds.values()))
    assert fb.gamma >= dense * (1 - 1e-6)
    gammas = []
    for rate, method, solver in ((None, "kyp", "CLARABEL"), (0.2, "kyp", "CLARABEL"), (0.0, "kyp", "CLARABEL"),
                                 (0.2, "frequency", "IPM")):
        unc = {n: SLTV(b, rate=rate) for n, b in bounds.items()}
        res = analyze(lft, unc, method=method, solver=solver)
        assert res.verified, (rate, method, res.message)
        gammas.append(res.gamma)
    # an upper bound of the robust gain never lies below a frozen system's gain (1e-9: rounding of
    # the sweep; the verified gammas carry the LMI margin, about 1e-6 relative, above the truth)
    assert min(gammas) >= fb.gamma * (1 - 1e-9)
    assert fb.ratio(gammas[0]) == pytest.approx(gammas[0] / fb.gamma)


def test_settings_are_checked():
    lft = _pole_and_gain()
    with pytest.raises(ConfigError, match="missing"):
        frozen_bound(lft, {"a": SLTV((0.0, 0.5))})
    with pytest.raises(ConfigError, match="points_per_axis"):
        frozen_bound(lft, {"a": SLTV((0.0, 0.5)), "b": SLTV((0.0, 0.5))}, points_per_axis=1)
    with pytest.raises(ConfigError, match="max_points"):
        frozen_bound(lft, {"a": SLTV((0.0, 0.5)), "b": SLTV((0.0, 0.5))}, max_points=4)
    with pytest.raises(ConfigError, match="performance inputs"):
        frozen_bound(lft, {"a": SLTV((0.0, 0.5)), "b": SLTV((0.0, 0.5))}, L2Gain(inputs=[0]),
                     signals=[BandedWhite(channels=[1])])
