"""Tests of pipeline.iqc.ipm, the structure-exploiting interior-point method of the frequency route."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from lftgym import LFT, StateSpace
from lftgym.errors import ConfigError
from pipeline.iqc import SLTV, BandedWhite, NormBounded, analyze, hinf_norm
from pipeline.iqc import frequency as fd
from pipeline.iqc import ipm
from pipeline.iqc.assembly import assemble
from pipeline.iqc.examples import random_lft
from pipeline.iqc.parametrisation import Parametrisation


def _problem():
    lft = random_lft(3, {"a": 2, "b": 1, "E": 2}, 3, 2, seed=4)
    unc = {"a": SLTV((-1, 1), rate=0.3), "b": SLTV((-0.5, 1.0)), "E": NormBounded(0.2, shape=(2, 1))}
    signals = [BandedWhite(channels=[2])]
    return lft, unc, signals


def test_affine_maps_reproduce_the_cvxpy_expressions():
    lft, unc, signals = _problem()
    aug, mults, terms, cons = assemble(lft, unc, signals=signals)
    par = Parametrisation(ipm._variables(terms, cons))
    rng = np.random.default_rng(0)
    maps = [(M, par.affine(M, par.size)) for _, M in terms]
    x = rng.standard_normal(par.size)
    par.assign(x)
    for M, (J, off) in maps:
        assert np.allclose(M.value.reshape(-1), J @ x + off, atol=1e-12)
    # symmetric variables are parametrised by their upper triangle
    D = next(v for v in par.variables if v.attributes.get("symmetric"))
    assert np.allclose(D.value, D.value.T)


def test_structured_schur_complement_equals_the_dense_formula():
    lft, unc, signals = _problem()
    aug, mults, terms, cons = assemble(lft, unc, signals=signals)
    phis = fd.responses(aug, np.array([0.0, 0.7, 2.1]))
    P = ipm.GridTemplate(aug, terms, cons, 1e-6).problem(phis)
    block = P.blocks[0]
    rng = np.random.default_rng(1)
    n, K = block.base.shape[1], block.base.shape[0]

    def spd():
        X = rng.standard_normal((K, n, n)) + 1j * rng.standard_normal((K, n, n))
        return X @ np.conj(np.swapaxes(X, 1, 2)) + np.eye(n)

    S, Z = spd(), spd()
    Sinv = np.linalg.inv(S)
    H = np.zeros((P.n_var, P.n_var))
    block.schur(Sinv, Z, H)
    A = [block.apply(e) for e in np.eye(P.n_var)]           # A_a for every coordinate
    dense = np.array([[sum(np.trace(A[a][k] @ Sinv[k] @ A[b][k] @ Z[k]).real for k in range(K))
                       for b in range(P.n_var)] for a in range(P.n_var)])
    assert np.allclose(H, dense, rtol=1e-10, atol=1e-10 * np.abs(dense).max())
    U = block.Yall @ Sinv @ block.Yall_h
    V = block.Yall @ Z @ block.Yall_h
    t0, sl = block.terms[0], block.slices[0]
    whole = ipm._pair(U[:, sl, sl], V[:, sl, sl], t0, t0)
    assert np.allclose(ipm._pair(U[:, sl, sl], V[:, sl, sl], t0, t0, chunk_bytes=1.0), whole, rtol=1e-12)
    R = rng.standard_normal((K, n, n))
    adj = block.adjoint(R, P.n_var)
    assert np.allclose(adj, [sum(np.trace(A[a][k] @ R[k]).real for k in range(K)) for a in range(P.n_var)])


def test_dg_classes_split_the_schur_complement_exactly():
    # a rate-bounded block of 12 channels: the D-G term is 48 x 48 and splits into a D and a G class
    lft = random_lft(3, {"a": 12}, 2, 2, seed=1)
    aug, mults, terms, cons = assemble(lft, {"a": SLTV((-0.2, 0.3), rate=0.1)})
    phis = fd.responses(aug, np.array([0.0, 0.4, 3.0]))
    P = ipm.GridTemplate(aug, terms, cons, 1e-6).problem(phis)
    block = P.blocks[0]
    dg = block.terms[0]
    assert dg.nz == 48 and [(c.size, len(c.placements), len(c.cols)) for c in dg.classes] == [(24, 2, 300), (24, 2, 276)]
    rng = np.random.default_rng(2)
    K, n = block.base.shape[:2]
    X = rng.standard_normal((2, K, n, n)) + 1j * rng.standard_normal((2, K, n, n))
    S, Z = (x @ np.conj(np.swapaxes(x, 1, 2)) + np.eye(n) for x in X)
    H = np.zeros((P.n_var, P.n_var))
    block.schur(np.linalg.inv(S), Z, H)
    for t in block.terms:            # one class per term: the formula checked against the dense one above
        t.classes = ipm._classes(t.J, t.nz, t.cols, max_blocks=1)
    whole = np.zeros_like(H)
    block.schur(np.linalg.inv(S), Z, whole)
    assert np.allclose(H, whole, rtol=1e-10, atol=1e-10 * np.abs(whole).max())


def test_ipm_matches_clarabel_on_the_grid_and_is_verified():
    lft, unc, signals = _problem()
    ref = analyze(lft, unc, solver="CLARABEL", signals=signals, method="frequency")
    res = analyze(lft, unc, solver="IPM", signals=signals, method="frequency")
    assert ref.verified and res.verified
    assert ref.ipm_iterations == 0 and res.ipm_iterations > 0
    assert res.gamma_solver == pytest.approx(ref.gamma_solver, rel=1e-5)
    assert res.gamma == pytest.approx(ref.gamma, rel=1e-3)


def test_ipm_without_uncertainty_gives_hinf_norm():
    lft = random_lft(4, {}, 2, 2, seed=0)
    p = lft.partition()
    res = analyze(lft, {}, solver="IPM", method="frequency")
    assert res.verified
    nominal = StateSpace(p["xx"], p["xu"], p["yx"], p["yu"], 1.0)
    assert res.gamma == pytest.approx(hinf_norm(nominal)[0], rel=1e-4)


def test_ipm_static_gain_plus_norm_bounded_is_exact():
    lft = LFT(np.array([[0.0, 1.0], [1.0, 2.0]]), 0, {"E": 1}, 1, 1, dt=1.0)
    res = analyze(lft, {"E": NormBounded(0.5)}, solver="IPM", method="frequency")
    assert res.verified and res.gamma == pytest.approx(2.5, rel=1e-4)


def test_ipm_reports_infeasible_and_exact_gain():
    lft = LFT(np.array([[0.5, 1.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 1, {"r": 1}, 1, 1, dt=1.0)
    bad = analyze(lft, {"r": SLTV((-0.8, 0.8))}, solver="IPM", method="frequency")
    assert bad.status == "infeasible" and bad.gamma is None and not bad.verified
    ok = analyze(lft, {"r": SLTV((-0.3, 0.3))}, solver="IPM", method="frequency")
    assert ok.verified and ok.gamma == pytest.approx(5.0, rel=1e-5)


def test_ipm_needs_the_frequency_route():
    lft = random_lft(2, {}, 1, 1, seed=0)
    with pytest.raises(ConfigError, match="frequency route"):
        analyze(lft, {}, solver="IPM", method="kyp")


def test_unknown_constraint_kind_is_refused():
    lft = random_lft(2, {}, 1, 1, seed=0)
    aug, _, terms, _ = assemble(lft, {})
    x = cp.Variable()
    with pytest.raises(TypeError, match="does not handle"):
        ipm.GridTemplate(aug, terms, [x == 1], 1e-6).problem(fd.responses(aug, np.array([0.0])))
    plain = ipm.GridTemplate(aug, terms, [], 1e-6).problem(fd.responses(aug, np.array([0.0, 1.0])))
    assert math.isfinite(ipm.solve_grid(plain).gamma2)


def test_slow_pole_gain_is_not_inflated_by_the_margin():
    # x(k+1) = 0.999 x + u, y = x: gain 1000 at w = 0, where |(zI - A)^-1 B| = 1000 as well; a margin
    # on the states instead of the free inputs would add eps * 1000^2 to the normalised gamma^2
    lft = LFT(np.array([[0.999, 1.0], [1.0, 0.0]]), 1, {}, 1, 1, dt=1.0)
    for eps in (1e-6, 1e-4):
        res = analyze(lft, {}, solver="IPM", method="frequency", eps=eps)
        assert res.verified and res.gamma == pytest.approx(1000.0, rel=1e-4)


def test_warm_start_on_a_refined_grid_reaches_the_cold_optimum_in_fewer_iterations():
    lft = random_lft(6, {"a": 3, "b": 2, "E": 3}, 3, 2, seed=7)
    unc = {"a": SLTV((-1, 1), rate=0.2), "b": SLTV((-0.5, 1.0)), "E": NormBounded(0.2, shape=(2, 2))}
    aug, _, terms, cons = assemble(lft, unc, signals=[BandedWhite(channels=[2])])
    template = ipm.GridTemplate(aug, terms, cons, 1e-6)
    coarse, added = np.linspace(0.0, np.pi, 6), np.array([0.3, 1.1, 2.4, 2.9])
    first = ipm.solve_grid(template.problem(fd.responses(aug, coarse)))
    fine = template.problem(fd.responses(aug, np.concatenate([coarse, added])))
    start = first.restart.extended(fine)
    assert start.S[0].shape[0] == 10 and np.linalg.eigvalsh(start.S[0]).min() > 0
    warm = ipm.solve_grid(fine, start=start)
    cold = ipm.solve_grid(fine)
    assert warm.status == cold.status == "optimal"
    assert warm.gamma2 == pytest.approx(cold.gamma2, rel=1e-5)
    assert first.gamma2 < cold.gamma2 * (1 + 1e-6)          # more frequencies: more constraints
    assert warm.iterations < cold.iterations


def test_an_iterate_that_no_longer_moves_is_reported_stalled_after_stall_iterations(monkeypatch):
    lft = random_lft(6, {"a": 3, "b": 2, "E": 3}, 3, 2, seed=7)
    unc = {"a": SLTV((-1, 1), rate=0.2), "b": SLTV((-0.5, 1.0)), "E": NormBounded(0.2, shape=(2, 2))}
    aug, _, terms, cons = assemble(lft, unc, signals=[BandedWhite(channels=[2])])
    problem = ipm.GridTemplate(aug, terms, cons, 1e-6).problem(fd.responses(aug, fd.initial_grid(aug, 24)))
    near = ipm.solve_grid(problem, gap_tol=1e-3)           # primal feasible, gap far above 100 gap_tol
    assert near.status == "optimal"
    monkeypatch.setattr(ipm, "_max_step", lambda factor, direction: 0.0)   # every step length 0
    frozen = ipm.solve_grid(problem, start=near.last, stall=5)
    # the gap cannot close: stopped at the first check (5 iterations after the first), the point unmoved
    assert frozen.status == "stalled" and frozen.iterations == 6
    assert frozen.gamma2 == near.gamma2 and np.array_equal(frozen.x, near.x)


def test_back_off_bisection_finds_the_smallest_back_off_that_holds():
    # no uncertainty: the FDI holds iff gamma2 >= ||G||^2 (normalised), so which back-offs hold is
    # known; the bisection must pick the same one as checking them all in order
    from pipeline.iqc.assembly import numeric_terms_and_problems
    from pipeline.iqc.whole_circle import BACKOFF, backed_off

    lft = random_lft(4, {}, 2, 2, seed=0)
    aug, mults, _, _ = assemble(lft, {})
    num_terms, problems = numeric_terms_and_problems(mults, aug)
    assert not problems
    p = lft.partition()
    g2 = hinf_norm(StateSpace(p["xx"], p["xu"], p["yx"], p["yu"], 1.0))[0] ** 2
    for below in (0.0, 1e-6, 1e-4, 5e-4):
        gamma2 = g2 * (1 - below)
        in_order = next(gamma2 * (1 + t) + t for t in BACKOFF
                        if fd.fdi_holds(aug, fd.numeric_Q(aug, num_terms, gamma2 * (1 + t) + t, 0.0))[0])
        found, t, (Q, failing, lam0) = backed_off(aug, num_terms, gamma2)
        assert found == in_order == gamma2 * (1 + t) + t and found >= g2 * (1 - 1e-9) and lam0 < 0
    none, t, (Q, failing, _) = backed_off(aug, num_terms, 0.5 * g2)
    assert none is None and t is None and failing.size and not fd.fdi_holds(aug, Q)[0]


def test_screened_round_is_refined_early_or_finished_to_the_cold_optimum():
    from pipeline.iqc.frequency_route import _screened

    lft = random_lft(6, {"a": 3, "b": 2, "E": 3}, 3, 2, seed=7)
    unc = {"a": SLTV((-1, 1), rate=0.2), "b": SLTV((-0.5, 1.0)), "E": NormBounded(0.2, shape=(2, 2))}
    aug, mults, terms, cons = assemble(lft, unc, signals=[BandedWhite(channels=[2])])
    template = ipm.GridTemplate(aug, terms, cons, 1e-6)
    for omegas, holds in ((np.array([0.0, 1.5]), False), (fd.initial_grid(aug, 24), True)):
        problem = template.problem(fd.responses(aug, omegas))
        cold = ipm.solve_grid(problem)
        out, screen = _screened(aug, mults, problem, None, None, False)
        assert out.status == cold.status == "optimal"
        if holds:                    # went on to the IPM's own gap: the cold optimum
            assert screen is None and out.gamma2 == pytest.approx(cold.gamma2, rel=1e-6)
        else:                        # stopped at the screen's gap and refined from there
            assert not screen[0] and screen[1][1].size
            assert out.gamma2 == pytest.approx(cold.gamma2, rel=2e-3)


def test_refinement_that_ends_unverified_is_verified_with_a_wider_back_off():
    # poles 0.75 e^{+-i}: no pole adds its angle to the grid, so grid = 1 is w = 0 alone and one
    # round's multipliers (here gamma alone) fail near the resonance; the wide back-offs must
    # then give a verified gamma above the true gain, and more rounds the tight one
    a = 0.75 * np.array([[math.cos(1.0), -math.sin(1.0)], [math.sin(1.0), math.cos(1.0)]])
    G = np.block([[a, np.array([[1.0], [0.0]])], [np.array([[1.0, 0.0, 0.0]])]])
    lft = LFT(G, 2, {}, 1, 1, dt=1.0)
    z = np.exp(1j * np.linspace(0.0, np.pi, 200001))
    dense = np.abs((z - a[0, 0]) / ((z - a[0, 0]) ** 2 + a[1, 0] ** 2)).max()  # C (zI - A)^-1 B
    loose = analyze(lft, {}, solver="IPM", method="frequency", grid=1, max_rounds=1)
    assert loose.verified and "raised" in loose.message and loose.backoff > 1e-3
    assert loose.gamma >= dense and loose.gamma_solver < 0.9 * dense
    normalised = loose.gamma_solver / loose.output_scale
    assert loose.gamma <= math.sqrt(2 * normalised ** 2 + 1) * loose.output_scale * (1 + 1e-12)
    tight = analyze(lft, {}, solver="IPM", method="frequency", grid=1, max_rounds=8)
    assert tight.verified and "raised" not in tight.message and tight.backoff <= 1e-3
    assert tight.gamma == pytest.approx(dense, rel=1e-4) and tight.gamma < loose.gamma
