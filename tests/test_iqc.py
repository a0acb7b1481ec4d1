"""Tests of pipeline.iqc: exact answers, independent H-inf norms, simulations, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from lftgym import LFT, StateSpace
from lftgym.errors import ConfigError
from pipeline.iqc import SLTV, BandedWhite, L2Gain, NormBounded, analyze, hinf_norm
from pipeline.iqc.analysis import scale_outputs
from pipeline.iqc.examples import random_lft
from pipeline.iqc.frequency import fdi_holds, responses
from pipeline.iqc.hinf import frozen, sigma_max
from pipeline.iqc.multipliers import band_weights

_AB = {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}


def _nominal(lft: LFT) -> StateSpace:
    p = lft.partition()
    return StateSpace(p["xx"], p["xu"], p["yx"], p["yu"], 1.0)


@pytest.fixture(scope="module")
def sltv_lft() -> LFT:
    return random_lft(3, {"a": 2, "b": 1}, 1, 1, seed=1)


@pytest.fixture(scope="module")
def rate_gammas(sltv_lft):
    """gamma for arbitrary variation and for decreasing rate bounds (KYP, Clarabel)."""
    out = {}
    for rate in (None, 2.0, 0.5, 0.1, 0.0):
        res = analyze(sltv_lft, {"a": SLTV((-1, 1), rate=rate), "b": SLTV((-0.5, 1), rate=rate)})
        assert res.verified, res.message
        out[rate] = res.gamma
    return out


def test_hinf_sweep_matches_dense_grid():
    ss = _nominal(random_lft(4, {}, 2, 2, seed=0))
    g, w = hinf_norm(ss)
    dense = sigma_max(ss, np.linspace(0, np.pi, 100001)).max()
    assert dense <= g * (1 + 1e-12)
    assert g == pytest.approx(dense, rel=1e-6)
    assert sigma_max(ss, w)[0] == pytest.approx(g, rel=1e-12)


@pytest.mark.parametrize("method,solver", [("kyp", "CLARABEL"), ("kyp", "SCS"), ("frequency", "CLARABEL")])
def test_no_uncertainty_gives_hinf_norm(method, solver):
    lft = random_lft(4, {}, 2, 2, seed=0)
    res = analyze(lft, {}, solver=solver, method=method)
    assert res.verified and res.status == "verified"
    assert res.gamma == pytest.approx(hinf_norm(_nominal(lft))[0], rel=1e-4)
    assert res.lmi_dim == (4 + 2 if method == "kyp" else 2)


def test_performance_channels_select_a_subsystem():
    lft = random_lft(4, {}, 2, 2, seed=3)
    p = lft.partition()
    sub = StateSpace(p["xx"], p["xu"][:, [1]], p["yx"][[0]], p["yu"][[0]][:, [1]], 1.0)
    res = analyze(lft, {}, L2Gain(inputs=[1], outputs=[0]))
    assert res.gamma == pytest.approx(hinf_norm(sub)[0], rel=1e-4)


@pytest.mark.parametrize("desc", [NormBounded(0.5), NormBounded(0.5, nonlinear=False, basis_length=2, pole=-0.6)])
@pytest.mark.parametrize("method", ["kyp", "frequency"])
def test_static_gain_plus_norm_bounded(desc, method):
    k = 2.0   # y = (k + Delta_E) d: varphi = d, y = k d + vartheta
    lft = LFT(np.array([[0.0, 1.0], [1.0, k]]), 0, {"E": 1}, 1, 1, dt=1.0)
    res = analyze(lft, {"E": desc}, method=method)
    assert res.verified
    assert res.gamma == pytest.approx(k + desc.beta, rel=1e-4)


def test_rectangular_norm_bounded_is_padded_exactly():
    # Delta_E is 1 x 2 in a 2 x 2 block; varphi = [a d; b d], y = k d + vartheta_1 + 5 vartheta_2
    # (vartheta_2 is padding). The gain is k + beta sqrt(a^2 + b^2).
    k, a, b, beta = 1.0, 0.6, 0.8, 0.3
    G = np.array([[0.0, 0.0, a], [0.0, 0.0, b], [1.0, 5.0, k]])
    lft = LFT(G, 0, {"E": 2}, 1, 1, dt=1.0)
    res = analyze(lft, {"E": NormBounded(beta, shape=(1, 2))})
    assert res.gamma == pytest.approx(k + beta * math.hypot(a, b), rel=1e-4)
    full = analyze(lft, {"E": NormBounded(beta)})
    assert full.gamma > res.gamma * 1.5


def test_sltv_bound_exceeds_frozen_and_simulated_gains(sltv_lft, rate_gammas):
    bounds = {"a": (-1.0, 1.0), "b": (-0.5, 1.0)}
    grid = [[ra, rb] for ra in np.linspace(-1, 1, 7) for rb in np.linspace(-0.5, 1, 7)]
    frozen_max = max(hinf_norm(frozen(sltv_lft, r))[0] for r in grid)
    assert frozen_max <= rate_gammas[0.0] * (1 + 1e-6)
    rng = np.random.default_rng(7)
    for rate in (None, 0.5, 0.1):
        nu = np.inf if rate is None else rate
        B, T = 64, 120
        rho = np.empty((B, T, 2))
        for j, (lo, hi) in enumerate(bounds.values()):
            rho[:, 0, j] = rng.uniform(lo, hi, B)
            steps = rng.uniform(-1, 1, (B, T - 1)) * min(nu, hi - lo)
            steps[: B // 2] = np.sign(steps[: B // 2]) * min(nu, hi - lo)   # bang-bang at the rate bound
            for t in range(1, T):
                rho[:, t, j] = np.clip(rho[:, t - 1, j] + steps[:, t - 1], lo, hi)
            assert np.all(np.abs(np.diff(rho[..., j], axis=1)) <= nu + 1e-12)
        u = rng.standard_normal((B, T, 1))
        u[: B // 2, :, 0] = np.sin(np.outer(rng.uniform(0, np.pi, B // 2), np.arange(T)))
        x = np.zeros((B, 3))
        y = np.empty((B, T, 1))
        for t in range(T):
            M = sltv_lft.matrices(rho[:, t])
            xu = np.concatenate([x, u[:, t]], axis=1)
            out = np.einsum("bij,bj->bi", M, xu)
            x, y[:, t] = out[:, :3], out[:, 3:]
        gains = np.linalg.norm(y, axis=(1, 2)) / np.linalg.norm(u, axis=(1, 2))
        assert gains.max() <= rate_gammas[rate]
        assert gains.max() > 0.3 * rate_gammas[rate]   # the simulations are not trivially small


def test_tighter_rate_never_gives_larger_gamma(rate_gammas):
    seq = [rate_gammas[r] for r in (None, 2.0, 0.5, 0.1, 0.0)]
    assert all(b <= a * (1 + 1e-5) for a, b in zip(seq, seq[1:]))   # solver accuracy
    assert seq[-1] < seq[0] * 0.99   # the rate bound does make a difference here


def test_rate_bounded_with_basis_length_one_is_dg(sltv_lft, rate_gammas):
    res = analyze(sltv_lft, {"a": SLTV((-1, 1), rate=0.1, basis_length=1),
                             "b": SLTV((-0.5, 1), rate=0.1, basis_length=1)})
    assert res.gamma == pytest.approx(rate_gammas[None], rel=1e-5)
    dg = res.multipliers["a"]
    assert np.allclose(dg["G"], -dg["G"].T) and np.linalg.eigvalsh(dg["D"]).min() >= -1e-12


def test_frequency_route_matches_kyp(sltv_lft, rate_gammas):
    res = analyze(sltv_lft, {"a": SLTV((-1, 1), rate=0.5), "b": SLTV((-0.5, 1), rate=0.5)},
                  method="frequency")
    assert res.verified
    assert res.gamma == pytest.approx(rate_gammas[0.5], rel=2e-3)


def test_pencil_test_agrees_with_a_dense_sweep():
    lft = random_lft(4, {}, 2, 2, seed=0)
    g = hinf_norm(_nominal(lft))[0]
    from pipeline.iqc.assembly import recentre
    from pipeline.iqc.kyp import PlantSignals
    from pipeline.iqc.kyp import Augmented
    aug = Augmented(PlantSignals(recentre(lft, np.zeros(0)), np.zeros(0, int), 0, [0, 1], [0, 1]))
    aug.finalize()
    Fy, Fd = aug.perf()
    for gamma, expect in ((1.001 * g, True), (0.999 * g, False)):
        ok, crossings, _ = fdi_holds(aug, Fy.T @ Fy - gamma ** 2 * Fd.T @ Fd)
        assert ok is expect
        if not expect:   # the crossings bracket the peak frequency
            w = hinf_norm(_nominal(lft))[1]
            assert crossings.min() < w < crossings.max()
            phi = responses(aug, crossings)
            lam = [np.linalg.eigvalsh(p.conj().T @ (Fy.T @ Fy - gamma ** 2 * Fd.T @ Fd) @ p).max() for p in phi]
            assert np.allclose(lam, 0, atol=1e-6)


def test_fdi_failure_the_pencil_misses_is_located_by_the_probe(monkeypatch):
    # when rounding hides the crossings, the cross-check must still fail and say where
    import pipeline.iqc.frequency as fd_mod
    lft = random_lft(4, {}, 2, 2, seed=0)
    g, w_peak = hinf_norm(_nominal(lft))
    from pipeline.iqc.assembly import recentre
    from pipeline.iqc.kyp import PlantSignals
    from pipeline.iqc.kyp import Augmented
    aug = Augmented(PlantSignals(recentre(lft, np.zeros(0)), np.zeros(0, int), 0, [0, 1], [0, 1]))
    aug.finalize()
    Fy, Fd = aug.perf()
    Q = Fy.T @ Fy - (0.9 * g) ** 2 * Fd.T @ Fd
    monkeypatch.setattr(fd_mod, "pencil_eigenvalues", lambda aug, Q: np.zeros(0, complex))
    ok, failing, lam0 = fdi_holds(aug, Q)
    assert not ok and failing.size and lam0 < 0
    lam = [np.linalg.eigvalsh(p.conj().T @ Q @ p).max() for p in responses(aug, failing)]
    assert min(lam) >= 0 and failing.min() <= w_peak <= failing.max() + np.pi / 127


def test_band_weights_are_the_band_integrals():
    omega = 2 * np.pi / 3
    w = band_weights(omega, (-0.9, 0.0, 0.9))
    expect = [omega] + [quad(lambda t: np.real(1 / (np.exp(1j * t) - p)), 0, omega)[0] for p in (-0.9, 0.0, 0.9)]
    assert np.allclose(w, expect, rtol=1e-10)


@pytest.mark.parametrize("method", ["kyp", "frequency"])
def test_banded_white_lies_between_band_rms_and_hinf(method):
    # x(k+1) = 0.9 x + d, y = x: low-pass with ||G||_inf = 10.
    lft = LFT(np.array([[0.9, 1.0], [1.0, 0.0]]), 1, {}, 1, 1, dt=1.0)
    omega = 2 * np.pi / 3
    res = analyze(lft, {}, signals=[BandedWhite(channels=[0], omega=omega, poles=(-0.9, 0.9))],
                  method=method)
    assert res.verified
    # every signal in the set has a flat spectrum on the band: its gain is the band rms of |G|
    rms = math.sqrt(quad(lambda t: 1 / abs(np.exp(1j * t) - 0.9) ** 2, 0, omega)[0] / omega)
    assert rms <= res.gamma
    # |G|^2 = 1/|z - 0.9|^2 lies in the span of the multiplier basis (pole 0.9): the bound is tight
    assert res.gamma == pytest.approx(rms, rel=1e-3)
    plain = analyze(lft, {})
    assert plain.gamma == pytest.approx(10.0, rel=1e-4)


def test_unstable_nominal_is_reported():
    lft = LFT(np.array([[1.1, 1.0], [1.0, 0.0]]), 1, {}, 1, 1, dt=1.0)
    res = analyze(lft, {})
    assert res.status == "unstable nominal" and res.gamma == math.inf and not res.verified


def test_infeasible_problem_is_reported():
    # x(k+1) = (0.5 + rho) x + u: stable at the centre rho = 0, unstable at rho = 0.8
    lft = LFT(np.array([[0.5, 1.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 1, {"r": 1}, 1, 1, dt=1.0)
    res = analyze(lft, {"r": SLTV((-0.8, 0.8))})
    assert res.status == "infeasible" and res.gamma is None and not res.verified
    ok = analyze(lft, {"r": SLTV((-0.3, 0.3))})   # |0.5 + rho| <= 0.8: gain <= 1 / 0.2
    assert ok.verified and ok.gamma == pytest.approx(5.0, rel=1e-5)


@pytest.mark.parametrize("make,match", [
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1)), "b": SLTV((-1, 1)), "zz": SLTV((-1, 1))}), "does not have"),
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1))}), "no description"),
    (lambda lft: SLTV((1.0, -1.0)), "a <= b"),
    (lambda lft: SLTV((-1.0, 1.0), rate=-0.1), "non-negative"),
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}, L2Gain(inputs=[3])), "do not exist"),
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}, L2Gain(outputs=[1])), "do not exist"),
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}, solver="NOPE"), "unknown"),
    (lambda lft: analyze(lft, {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}, signals=[BandedWhite([2])]), "not performance"),
    (lambda lft: SLTV((-1.0, 1.0), pole=1.0), "unit circle"),
    (lambda lft: NormBounded(-1.0), "non-negative"),
    (lambda lft: BandedWhite([0], omega=4.0), "omega"),
    (lambda lft: analyze(lft, _AB, eps=-1e-6), "eps .* >= 0"),
    (lambda lft: analyze(lft, _AB, eps=float("nan"), method="frequency", solver="IPM"), "eps .* finite"),
    (lambda lft: analyze(lft, _AB, method="frequency", grid=0), "grid must be a positive integer"),
    (lambda lft: analyze(lft, _AB, method="frequency", solver="IPM", max_rounds=0), "max_rounds must"),
    (lambda lft: analyze(lft, _AB, method="frequency", grid=2.5), "grid must be a positive integer"),
    (lambda lft: analyze(scale_outputs(lft, 1e200), _AB), "G: magnitude .* rescale"),
    (lambda lft: analyze(lft, {"a": SLTV((-1e200, 1e200)), "b": SLTV((-1, 1))}, method="frequency"),
     "block 'a': magnitude"),
])
def test_bad_input_raises_clear_errors(sltv_lft, make, match):
    # each mistake is a ConfigError whose message says what to fix (no solver is reached)
    with pytest.raises(ConfigError, match=match):
        make(sltv_lft)


def test_swapping_identity_of_the_rate_bounded_multiplier():
    # rho(k) [v; xi^v(k)] = [w; s(k)] exactly, with s(k+1) = A s + B w + q, q = delta eta,
    # eta(k) = xi^v(k+1): the identity the rate-bounded multiplier rests on.
    from pipeline.iqc.multipliers import chain_basis
    rng = np.random.default_rng(5)
    f = chain_basis(3, -0.4).kron(2)
    T = 40
    v = rng.standard_normal((T, 2))
    rho = np.cumsum(rng.uniform(-0.2, 0.2, T + 1))
    xi, s = np.zeros(4), np.zeros(4)
    for k in range(T):
        w = rho[k] * v[k]
        assert np.allclose(rho[k] * np.concatenate([v[k], xi]), np.concatenate([w, s]), atol=1e-12)
        eta = f.A @ xi + f.B @ v[k]
        s = f.A @ s + f.B @ w + (rho[k + 1] - rho[k]) * eta
        xi = eta


def test_well_posedness_test():
    from pipeline.iqc.assembly import assemble, well_posed

    def lft_with(gww):
        G = np.zeros((1 + 2 + 1, 1 + 2 + 1))
        G[0, 0], G[0, 3], G[3, 0] = 0.5, 1.0, 1.0
        G[1:3, 1:3] = gww
        return LFT(G, 1, {"a": 1, "b": 1}, 1, 1, dt=1.0)

    unc = {"a": SLTV((-1, 1)), "b": SLTV((-1, 1))}
    for gww, expect in (([[0.0, 5.0], [0.0, 0.0]], True), ([[0.0, 2.0], [2.0, 0.0]], False)):
        aug, mults, _, _ = assemble(lft_with(np.array(gww)), unc)
        assert well_posed(aug.sig, mults) is expect
    res = analyze(lft_with(np.array([[0.0, 2.0], [2.0, 0.0]])), unc)
    assert not res.verified and res.gamma is None


def test_recentring_preserves_the_lpv_matrices():
    from pipeline.iqc.assembly import recentre
    lft = random_lft(3, {"a": 2, "b": 1}, 2, 2, seed=9)
    centers = np.array([0.3, 0.3, -0.4])
    p = recentre(lft, centers)
    G = np.block([[p["xx"], p["xw"], p["xu"]], [p["wx"], p["ww"], p["wu"]], [p["yx"], p["yw"], p["yu"]]])
    shifted = LFT(G, 3, {"a": 2, "b": 1}, 2, 2, dt=1.0)
    rho = np.array([[0.5, -0.2], [-0.1, 0.6]])
    assert np.allclose(shifted.matrices(rho - [0.3, -0.4]), lft.matrices(rho), atol=1e-12)


def test_gamma_is_invariant_to_the_units_of_the_outputs():
    # The performance outputs are normalised by the nominal H-inf norm before solving, so an LFT
    # whose outputs are 1000 times larger gets exactly 1000 times the gamma (the same SDP).
    from pipeline.iqc.analysis import performance_scale, scale_outputs

    lft = random_lft(3, {"a": 2}, 2, 2, seed=5)
    unc = {"a": SLTV((-0.3, 0.3))}
    small = analyze(lft, unc, solver="CLARABEL")
    large = analyze(scale_outputs(lft, 1000.0), unc, solver="CLARABEL")
    assert small.verified and large.verified
    assert large.gamma == pytest.approx(1000.0 * small.gamma, rel=1e-9)
    assert large.output_scale == pytest.approx(1000.0 * performance_scale(lft, unc), rel=1e-9)
