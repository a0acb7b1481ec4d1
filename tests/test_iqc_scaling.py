"""The certificate checks and the H-inf references on badly scaled, lightly damped plants.

A family of plants with modes 1e-4 from the unit circle, each in several realisations of the
same transfer function (``B k``, ``C / k`` and diagonal changes of the state coordinates,
scalings from 1e-4 to 1e4). The reference gain of each realisation is computed independently of
the package, in 30-digit arithmetic (mpmath) from that realisation's own entries: a dense grid
clustered at the poles locates the peak, a golden-section search refines it. The reference is a
value of ``|G(e^{iw})|`` at one frequency, so it is a lower bound on the true gain: a certificate
at a gamma below it is wrong, and any check that accepts one is fooled.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest

from lftgym import LFT, StateSpace
from lftgym.control import hinf_norm as control_hinf_norm
from pipeline.iqc import NormBounded, analyze, hinf_norm
from pipeline.iqc.assembly import assemble
from pipeline.iqc.frequency import fdi_holds

PLANTS = {
    # name: (mode angles, pole radius, seed of B and C)
    "apart": ((0.3, 1.1), 0.9999, 0),
    "close": ((0.7, 0.7003), 0.9999, 1),
    "slow": ((0.05, 0.0503), 0.9999, 3),
}
REALISATIONS = {
    # name: (diagonal state change T (log10), k in B k, C / k)
    "own": ((0, 0, 0, 0), 0),
    "B*1e4": ((0, 0, 0, 0), 4),
    "B*1e-4": ((0, 0, 0, 0), -4),
    "T diag": ((-4, 3, 2, -3), 0),
    "T diag, B*1e4": ((4, -4, -1, 2), 4),
}


def _modal(angles, radius: float, seed: int):
    """Block-diagonal ``A`` (one rotation block per mode) and random ``B``, ``C``."""
    rng = np.random.default_rng(seed)
    n = 2 * len(angles)
    A = np.zeros((n, n))
    for i, th in enumerate(angles):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = radius * np.array([[np.cos(th), -np.sin(th)],
                                                                  [np.sin(th), np.cos(th)]])
    return A, rng.standard_normal((n, 1)), rng.standard_normal((1, n))


def _realise(plant: str, realisation: str):
    """``(A, B, C)`` of one realisation (A stays block diagonal: T is diagonal)."""
    A, B, C = _modal(*PLANTS[plant])
    logt, logk = REALISATIONS[realisation]
    t, k = 10.0 ** np.asarray(logt, float), 10.0 ** logk
    return A * t[None, :] / t[:, None], B / t[:, None] * k, C * t[None, :] / k


def _gain(A, B, C, z):
    """``|C (zI - A)^{-1} B|`` for block-diagonal A with 2 x 2 blocks, by the explicit inverse.

    Plain arithmetic: numpy arrays of z give a vectorised double-precision sweep, an mpmath
    number gives the 30-digit value (the entries are converted exactly).
    """
    num = mpmath.mpf if isinstance(z, mpmath.mpc) else float
    total = 0
    for i in range(0, A.shape[0], 2):
        a, b, c, d = (num(float(A[i + p, i + q])) for p, q in ((0, 0), (0, 1), (1, 0), (1, 1)))
        b1, b2, c1, c2 = (num(float(v)) for v in (B[i, 0], B[i + 1, 0], C[0, i], C[0, i + 1]))
        det = (z - a) * (z - d) - b * c
        total = total + (c1 * ((z - d) * b1 + b * b2) + c2 * (c * b1 + (z - a) * b2)) / det
    return abs(total)


def _reference(A, B, C) -> tuple[float, float]:
    """``(gain, w)``: the peak of ``|G|`` located on a dense grid, refined in 30 digits."""
    poles = np.linalg.eigvals(A)
    width = 1.0 - np.abs(poles)
    ws = np.unique(np.clip(np.concatenate(
        [np.linspace(0, np.pi, 20001)] +
        [abs(np.angle(p)) + h * np.linspace(-30, 30, 6001) for p, h in zip(poles, width)]), 0, np.pi))
    g = _gain(A, B, C, np.exp(1j * ws))
    i = int(np.argmax(g))
    with mpmath.workdps(30):
        a, b = mpmath.mpf(ws[max(i - 1, 0)]), mpmath.mpf(ws[min(i + 1, len(ws) - 1)])
        def f(w):
            return -_gain(A, B, C, mpmath.expj(w))

        r = (mpmath.sqrt(5) - 1) / 2
        c, d = b - r * (b - a), a + r * (b - a)
        fc, fd = f(c), f(d)
        for _ in range(90):
            if fc < fd:
                b, d, fd = d, c, fc
                c = b - r * (b - a)
                fc = f(c)
            else:
                a, c, fc = c, d, fd
                d = a + r * (b - a)
                fd = f(d)
        best = max(-fc, -fd, mpmath.mpf(float(g[i])))
        return float(best), float((a + b) / 2)


@pytest.fixture(scope="module")
def family():
    """Per (plant, realisation): the matrices and the reference gain."""
    out = {}
    for plant in PLANTS:
        for realisation in REALISATIONS:
            A, B, C = _realise(plant, realisation)
            out[plant, realisation] = (A, B, C, _reference(A, B, C)[0])
    return out


def _lft(A, B, C) -> LFT:
    return LFT(np.block([[A, B], [C, np.zeros((1, 1))]]), A.shape[0], {}, 1, 1, dt=1.0)


def test_the_reference_is_the_peak_of_the_transfer_function(family):
    # the realisations carry the same transfer function: their references agree to rounding,
    # and the reference exceeds a dense double-precision sweep of the well-conditioned one
    for plant in PLANTS:
        refs = [family[plant, r][3] for r in REALISATIONS]
        assert max(refs) == pytest.approx(min(refs), rel=1e-9)
        A, B, C, ref = family[plant, "own"]
        w = np.linspace(0.0, np.pi, 400001)
        assert _gain(A, B, C, np.exp(1j * w)).max() <= ref * (1 + 1e-12)


@pytest.mark.parametrize("realisation", REALISATIONS)
@pytest.mark.parametrize("plant", PLANTS)
def test_hinf_norms_reach_the_high_precision_gain(family, plant, realisation):
    A, B, C, ref = family[plant, realisation]
    ss = StateSpace(A, B, C, np.zeros((1, 1)), 1.0)
    for norm in (hinf_norm(ss)[0], control_hinf_norm(ss)[0]):
        assert norm == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("realisation", REALISATIONS)
@pytest.mark.parametrize("plant", PLANTS)
def test_whole_circle_check_is_right_in_every_realisation(family, plant, realisation):
    A, B, C, ref = family[plant, realisation]
    aug = assemble(_lft(A, B, C), {})[0]
    Fy, Fd = aug.perf()
    for factor, holds in ((1 - 1e-3, False), (1 - 1e-6, False), (1 + 1e-4, True)):
        ok, failing, _ = fdi_holds(aug, Fy.T @ Fy - (factor * ref) ** 2 * Fd.T @ Fd)
        assert ok is holds, (factor, failing)
        assert holds or failing.size


@pytest.mark.parametrize("realisation", REALISATIONS)
@pytest.mark.parametrize("plant", PLANTS)
def test_no_verified_gamma_is_below_the_gain(family, plant, realisation):
    # the frequency route must verify in every realisation, within 0.1 % of the gain; the KYP
    # route (coordinate-dependent, see pipeline.iqc.kyp) may fail to, but never verifies too low
    A, B, C, ref = family[plant, realisation]
    for solver in ("IPM", "CLARABEL"):
        res = analyze(_lft(A, B, C), {}, solver=solver, method="frequency")
        assert res.verified, (solver, res.status, res.message)
        assert ref <= res.gamma <= ref * (1 + 1e-3), solver
    kyp = analyze(_lft(A, B, C), {}, solver="CLARABEL", method="kyp")
    assert not kyp.verified or kyp.gamma >= ref


def test_kyp_margin_depends_on_the_state_coordinates_the_frequency_route_does_not():
    # x(k+1) = 0.999 x + k u, y = x / k: gain 1000 at w = 0 in every realisation, where x = 1000 k u.
    # The KYP margin eps |[x; u]|^2 adds eps (1 + (1000 k)^2) to the normalised gamma^2; the
    # frequency route's margin acts on u only.
    eps = 1e-6
    for k in (1e-3, 1.0, 3.0):
        lft = LFT(np.array([[0.999, k], [1.0 / k, 0.0]]), 1, {}, 1, 1, dt=1.0)
        kyp = analyze(lft, {}, eps=eps)
        assert kyp.verified
        assert kyp.gamma == pytest.approx(1000.0 * math.sqrt(1 + eps * (1 + (1000.0 * k) ** 2)), rel=1e-5)
        freq = analyze(lft, {}, solver="IPM", method="frequency", eps=eps)
        assert freq.verified and freq.gamma == pytest.approx(1000.0, rel=1e-5) and freq.gamma >= 1000.0


def _robust_plant(realisation: str):
    """The "close" plant with a norm-bounded block: ``x+ = A x + B1 theta + B2 d``,
    ``varphi = C1 x``, ``y = C2 x`` (one output each), in the given realisation."""
    A0, B2, C2 = _modal(*PLANTS["close"])
    rng = np.random.default_rng(11)
    B1, C1 = 0.3 * rng.standard_normal((4, 1)), 0.3 * rng.standard_normal((1, 4))
    logt, logk = REALISATIONS[realisation]
    t, k = 10.0 ** np.asarray(logt, float), 10.0 ** logk
    A = A0 * t[None, :] / t[:, None]
    B = np.hstack([B1, B2]) / t[:, None] * k
    C = np.vstack([C1, C2]) * t[None, :] / k
    G = np.block([[A, B], [C, np.zeros((2, 2))]])
    return LFT(G, 4, {"E": 1}, 1, 1, dt=1.0), (A0, np.hstack([B1, B2]), np.vstack([C1, C2]))


def _psi(base, w: np.ndarray) -> np.ndarray:
    """``[G(e^{iw}); I]`` of the well-conditioned realisation, shape ``(N, 4, 2)``."""
    A, B, C = base
    resp = C @ np.linalg.solve(np.exp(1j * w)[:, None, None] * np.eye(4) - A, np.broadcast_to(B, (len(w), 4, 2)))
    return np.concatenate([resp, np.broadcast_to(np.eye(2), resp.shape)], axis=1)


def _needed_gamma2(psi: np.ndarray, beta: float, x: float) -> np.ndarray:
    """Smallest gamma^2 making ``Lambda(w) = Psi^* diag(x b^2, 1, -x, -gamma^2) Psi < 0`` at each
    w, and inf where the theta-theta entry is not negative (no gamma does)."""
    L = np.conj(np.swapaxes(psi, 1, 2)) @ np.diag([x * beta ** 2, 1.0, -x, 0.0]) @ psi
    tt, td, dd = L[:, 0, 0].real, L[:, 0, 1], L[:, 1, 1].real
    return np.where(tt < 0, dd - np.abs(td) ** 2 / np.where(tt < 0, tt, -1.0), np.inf)


def test_a_perturbed_multiplier_is_rejected_in_every_realisation():
    # Delta_E with ||Delta_E|| <= beta and the static multiplier x (beta^2 |varphi|^2 - |theta|^2):
    # the certificate (x, gamma) is right iff Lambda < 0 on the whole circle. Below x_low the
    # theta-theta entry of Lambda turns positive in a narrow band at the lightly damped modes.
    base = _robust_plant("own")[1]
    poles = np.linalg.eigvals(base[0])
    w = np.unique(np.clip(np.concatenate([np.linspace(0, np.pi, 20001)] + [
        abs(np.angle(p)) + (1 - abs(p)) * np.linspace(-30, 30, 12001) for p in poles]), 0, np.pi))
    psi = _psi(base, w)
    G = psi[:, :2, :]
    beta = 0.5 / np.abs(G[:, 0, 0]).max()      # half the small-gain limit of the theta loop
    x_low = np.max(np.abs(G[:, 1, 0]) ** 2 / (1 - beta ** 2 * np.abs(G[:, 0, 0]) ** 2))
    xs = x_low * np.geomspace(1.01, 100.0, 41)
    needed = np.array([_needed_gamma2(psi, beta, x).max() for x in xs])
    x_opt, gamma = xs[np.argmin(needed)], math.sqrt(needed.min()) * (1 + 1e-3)
    x_wrong = x_low * (1 - 1e-6)
    band = np.isinf(_needed_gamma2(psi, beta, x_wrong))      # checked here, independently
    assert band.any() and np.ptp(w[band]) < 1e-5            # it fails, in a band narrower than 1e-5
    for realisation in REALISATIONS:
        aug = assemble(_robust_plant(realisation)[0], {"E": NormBounded(beta)})[0]
        assert fdi_holds(aug, _certificate(aug, beta, x_opt, gamma))[0], realisation
        ok, failing, _ = fdi_holds(aug, _certificate(aug, beta, x_wrong, gamma))
        assert not ok and failing.size, realisation


def _certificate(aug, beta: float, x: float, gamma: float) -> np.ndarray:
    """``Q = x (beta^2 Fphi' Fphi - Ftheta' Ftheta) + Fy' Fy - gamma^2 Fd' Fd`` over ``[X; U]``."""
    Fphi, Ftheta = aug.lift(aug.sig.phi([0])), aug.lift(aug.sig.theta([0]))
    Fy, Fd = aug.perf()
    return x * (beta ** 2 * Fphi.T @ Fphi - Ftheta.T @ Ftheta) + Fy.T @ Fy - gamma ** 2 * Fd.T @ Fd
