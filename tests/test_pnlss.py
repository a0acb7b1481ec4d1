"""PNLSS estimation: exact coefficients, held-out accuracy, the integrator, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from lftgym import ConfigError, Envelope, EnvelopeError, SolverError
from lftgym.systems.small import academic, duffing, pendulum
from lftgym.systems.uas import eom, trim
from pipeline.pnlss import PNLSS, monomials, one_step

DT = 0.01


@pytest.fixture(scope="module")
def academic_fit():
    s = academic()
    return s, PNLSS(dt=DT, degree=2, n_samples=400, seed=1).fit(s.system, s.envelope, s.x0, s.u0)


def test_academic_recovers_the_polynomial(academic_fit):
    s, est = academic_fit
    assert [e.tolist() for e in est.exponents_] == [[[0, 2, 0]], [[1, 1, 0]]]
    # x(tau) = x + tau f + tau^2/2 (df/dx) f + ...: the x2^2 (x1 x2) coefficient of the
    # one-step discrepancy is tau - 2.5 tau^2 + O(tau^3) for both states (the plain tau would
    # miss by 2.5 tau^2 = 2.5e-4).
    for coef in est.coefficients_:
        assert abs(coef[0] - (DT - 2.5 * DT**2)) < 2e-5
    # y = x1 + x2^2 is static and exactly polynomial: its coefficient is recovered exactly.
    assert est.output_exponents_[0].tolist() == [[0, 2, 0]]
    assert abs(est.output_coefficients_[0][0] - 1.0) < 1e-7
    assert est.report_[-1].kind == "output" and est.report_[-1].one_step_error < 1e-7
    assert est.E_.shape == (2, 2) and est.E_[0, 1] == 0.0 and est.E_[0, 0] == est.coefficients_[0][0]
    # Nominal part: exact ZOH of the Jacobian.
    jac = np.array([[-1.0, 0.0], [0.0, -2.0]])
    np.testing.assert_allclose(est.A_d_, expm(jac * DT), rtol=1e-12)


def test_model_prediction_matches_the_terms(academic_fit):
    _, est = academic_fit
    z = np.array([[0.3, -0.7, 0.2]])
    want_x1 = est.A_d_[0] @ z[0, :2] + est.B_d_[0, 0] * 0.2 + est.coefficients_[0][0] * 0.49
    assert est.model_.predict(z)[0, 0] == pytest.approx(want_x1, rel=1e-14)
    assert monomials(z, np.array([[1, 2, 0]]))[0, 0] == pytest.approx(0.3 * 0.49)


@pytest.mark.parametrize(("make", "bound"), [(pendulum, 1e-4), (duffing, 3e-4)])
def test_held_out_error_is_small(make, bound):
    s = make()
    est = PNLSS(dt=DT, degree=5, n_samples=600, seed=0).fit(s.system, s.envelope, s.x0, s.u0)
    rate = est.report_[1]
    assert rate.library_size == 4 and rate.full_library_size == 52      # theta^2..theta^5
    # What is left is mostly the flow's cross terms (theta^2 rate), outside f's structure.
    assert rate.one_step_error < bound and rate.one_step_error < 0.05 * rate.linear_error
    assert est.report_[0].nonzeros == 0 and est.report_[0].one_step_error < 1e-4  # linear f


def test_sampling_only_the_nonlinear_variables():
    s = pendulum()
    kw = dict(dt=DT, degree=5, n_samples=300, sigma=0.01)        # small sigma: near least squares
    full = PNLSS(**kw).fit(s.system, s.envelope, s.x0, s.u0)
    only = PNLSS(**kw, sample="nonlinear").fit(s.system, s.envelope, s.x0, s.u0)
    # With rate = torque = 0 the flow's cross terms (theta^2 rate) vanish and the theta^3, theta^5
    # terms explain the discrepancy to 1e-4; with every variable sampled ~2 % is left.
    assert only.report_[1].discrepancy_error < 1e-3 < 0.01 < full.report_[1].discrepancy_error
    with pytest.raises(ConfigError, match="does not bound"):
        PNLSS(dt=DT, sample=["theta", "omega"]).fit(s.system, s.envelope, s.x0, s.u0)


def test_integrator_matches_solve_ivp():
    s = pendulum()
    x = np.array([[1.1, -2.5], [-0.4, 2.0]])
    u = np.array([[1.5], [-2.0]])
    got, substeps = one_step(s.system, x, u, 0.05)
    assert substeps >= 8
    for xi, ui, gi in zip(x, u, got):
        ref = solve_ivp(lambda t, y: s.system.f(y, ui), (0, 0.05), xi, rtol=1e-13, atol=1e-14,
                        method="DOP853").y[:, -1]
        np.testing.assert_allclose(gi, ref, atol=1e-10, rtol=0)


def test_uas_with_few_samples():
    condition = trim(25.0)
    x0 = condition.x
    env = Envelope({"p": (-0.5, 0.5), "q": (-0.5, 0.5), "r": (-0.5, 0.5), "u": (x0[3] - 3, x0[3] + 3),
                    "v": (-3, 3), "w": (x0[5] - 3, x0[5] + 3), "phi": (-0.5, 0.5),
                    "theta": (x0[7] - 0.3, x0[7] + 0.3), "psi": (-0.5, 0.5)})
    est = PNLSS(dt=0.02, degree=3, n_samples=300, seed=0).fit(eom(), env, x0, condition.u)
    report = {r.name: r for r in est.report_}
    assert report["pn"].library_size == 39 and report["pn"].full_library_size == 1311
    assert len(report) == 12                        # h is the identity: no output equations
    for r in est.report_:
        assert r.one_step_error < 0.1 * r.linear_error, r


def test_bad_input():
    s = academic()
    fit = PNLSS(dt=DT, degree=2, n_samples=50)
    with pytest.raises(EnvelopeError, match="does not contain the operating point"):
        fit.fit(s.system, Envelope({"x1": (0.5, 1.0), "x2": (-1, 1), "u": (-1, 1)}), s.x0, s.u0)
    with pytest.raises(EnvelopeError, match="does not bound"):
        fit.fit(s.system, Envelope({"x1": (-1, 1), "u": (-1, 1)}), s.x0, s.u0)
    with pytest.raises(ConfigError, match=">= 2"):
        PNLSS(dt=DT, degree=1).fit(s.system, s.envelope, s.x0, s.u0)
    with pytest.raises(ConfigError, match="unknown variable"):
        PNLSS(dt=DT, override={"x1": {"nonlinear": ["x3"]}}).fit(s.system, s.envelope, s.x0, s.u0)
    with pytest.raises(SolverError, match="status 'user_limit'"):
        PNLSS(dt=DT, degree=3, n_samples=100, solver_options={"max_iter": 1}).fit(
            s.system, s.envelope, s.x0, s.u0)
    with pytest.raises(ConfigError, match="sigma"):
        PNLSS(dt=DT, sigma=-1.0).fit(s.system, s.envelope, s.x0, s.u0)
