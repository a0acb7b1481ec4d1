"""Tests of the CFNN parameter reduction (pipeline.cfnn): loss, network, reduced system, PCA."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from lftgym import ConfigError, PolyLPV, ShapeError
from pipeline.cfnn import (CFNN, CascadeNet, PCAReduction, TorchPolyLPV, expand_lpv,
                           trajectory_bounds)


def random_lpv(l: int, degree: int, *, nx: int = 3, nu: int = 2, ny: int = 1, seed: int = 0,
               density: float = 0.5) -> PolyLPV:
    """A random PolyLPV with terms up to ``degree`` and some rank-one coefficients."""
    rng = np.random.default_rng(seed)
    terms = {(0,) * l: rng.normal(size=(nx + ny, nx + nu))}
    for exp in itertools.product(range(degree + 1), repeat=l):
        if 0 < sum(exp) <= degree and rng.random() < density:
            c = rng.normal(size=(nx + ny, nx + nu))
            terms[exp] = c if rng.random() < 0.5 else np.outer(c[:, 0], c[0])
    return PolyLPV([f"r{i}" for i in range(l)], terms, nx, nu)


def selection(l: int, width: int) -> np.ndarray:
    """W1 selecting the first l entries of z_bar."""
    W1 = np.zeros((l, width))
    W1[:, :l] = np.eye(l)
    return W1


def rank_m_data(l: int, m: int, width: int, n: int, seed: int, *, offset: bool = True) -> np.ndarray:
    """Samples whose rho = W1 z lies on an m-dimensional affine subspace (through 0 without ``offset``)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, width))
    basis = np.linalg.qr(rng.normal(size=(l, m)))[0]
    z[:, :l] = (0.5 * rng.normal(size=(n, m))) @ basis.T + (rng.normal(size=l) if offset else 0.0)
    return z


@pytest.fixture(scope="module")
def lpv3() -> PolyLPV:
    return random_lpv(3, 2, seed=3, density=0.8)


def test_torch_matrices_equal_polylpv_float64():
    lpv = random_lpv(4, 4, seed=1)
    rho = np.random.default_rng(2).normal(size=(7, 5, 4))
    got = TorchPolyLPV(lpv).matrices(rho).numpy()
    assert got.shape == (7, 5, lpv.nx + lpv.ny, lpv.nx + lpv.nu)
    np.testing.assert_allclose(got, lpv.matrices(rho), rtol=1e-12, atol=1e-12)


def test_torch_monomial_gradient_is_exact_at_zero():
    lpv = PolyLPV(["a", "b"], {(0, 0): np.eye(2, 3), (1, 0): np.ones((2, 3)), (2, 1): np.ones((2, 3)),
                               (0, 3): np.ones((2, 3))}, 2, 1)
    rho = torch.tensor([[0.0, 0.0], [2.0, -1.0]], dtype=torch.float64, requires_grad=True)
    mono = TorchPolyLPV(lpv).monomials(rho)
    grad = torch.autograd.grad(mono[:, 2].sum(), rho, retain_graph=True)[0]       # d(a^2 b) = (2ab, a^2)
    np.testing.assert_allclose(grad.numpy(), [[0.0, 0.0], [-4.0, 4.0]], atol=0)
    grad1 = torch.autograd.grad(mono[:, 1].sum(), rho)[0]      # d(a) = (1, 0), also at 0
    np.testing.assert_allclose(grad1.numpy(), [[1.0, 0.0], [1.0, 0.0]], atol=0)


def test_data_loss_matches_numpy(lpv3):
    rng = np.random.default_rng(4)
    rho, rho_hat, w = rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), rng.normal(size=(50, 5))
    dm = lpv3.matrices(rho) - lpv3.matrices(rho_hat)
    expected = np.mean(np.sum(np.einsum("nrc,nc->nr", dm, w) ** 2, axis=1))
    got = TorchPolyLPV(lpv3).mean_data_loss(rho, rho_hat, w, chunk=16)
    assert got == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("l, degree, m", [(3, 2, 1), (4, 4, 2), (5, 3, 3)])
def test_expand_lpv_equals_m_at_decoded_rho(l, degree, m):
    lpv = random_lpv(l, degree, seed=l + degree)
    rng = np.random.default_rng(5)
    W, b = rng.normal(size=(l, m)), rng.normal(size=l)
    reduced = expand_lpv(lpv, W, b)
    assert reduced.n_params == m and reduced.degree <= lpv.degree
    mu = rng.normal(size=(20, m))
    expected = lpv.matrices(mu @ W.T + b)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(reduced.matrices(mu), expected, rtol=0, atol=1e-9 * scale)


def test_expand_lpv_of_a_constant_decoder_is_lti():
    lpv = random_lpv(3, 2, seed=7)
    b = np.array([0.3, -1.0, 2.0])
    reduced = expand_lpv(lpv, np.zeros((3, 1)), b)
    assert list(reduced.terms) == [(0,)]
    np.testing.assert_allclose(reduced.coefficients[0], lpv.matrices(b), atol=1e-12)


def test_pca_is_exact_on_rank_m_data_and_not_below(lpv3):
    # the affine PCA on an affine subspace, the trim-exact one (about rho = 0) on a subspace through 0
    for trim_exact, offset in ((False, True), (True, False)):
        z = rank_m_data(3, 2, 5, 600, seed=8, offset=offset)
        exact = PCAReduction(m=2, trim_exact=trim_exact).fit(lpv3, selection(3, 5), z)
        assert exact.val_loss_ < 1e-20 and exact.train_loss_ < 1e-20
        short = PCAReduction(m=1, trim_exact=trim_exact).fit(lpv3, selection(3, 5), z)
        assert short.val_loss_ > 1e-3
    # a trim-exact reduction cannot follow an offset subspace (rho_hat(0) = 0): far from exact
    z = rank_m_data(3, 2, 5, 600, seed=8)
    assert PCAReduction(m=2).fit(lpv3, selection(3, 5), z).val_loss_ > 1e-3


def test_cfnn_training_drives_loss_near_zero_on_rank_m_data(lpv3):
    z = rank_m_data(3, 1, 5, 1500, seed=9)
    W1 = selection(3, 5)
    rho = z @ W1.T
    t = TorchPolyLPV(lpv3)
    baseline = t.mean_data_loss(rho, np.tile(rho.mean(0), (rho.shape[0], 1)), z)   # m = 0
    # The data's line does not pass through rho = 0, so the decoder needs its bias (eq. (12) as it
    # stands, not the trim-exact form, whose rho_hat spans a subspace through 0).
    fit = CFNN(m=1, init="random", sigma_bar=0.0, lr=3e-2, max_epochs=60, patience=60, trim_exact=False,
               seed=1).fit(lpv3, W1, z)
    # From a random start near the m = 0 loss to below 1 % of it; tanh makes the exact inverse
    # a limit (small encoder weights, large decoder weights), so the loss keeps falling slowly.
    assert fit.history_[0]["val_loss"] > 0.3 * baseline and fit.best_epoch_ > 30
    assert fit.val_loss_ < 1e-2 * baseline
    # A network whose decoder inverts its encoder (the PCA start: the linear path, tanh at zero): ~0.
    inverse = CFNN(m=1, max_epochs=1, trim_exact=False, seed=1).fit(lpv3, W1, z)
    assert inverse.history_[0]["val_loss"] < 1e-5 * baseline


def test_cfnn_is_reproducible_with_a_seed(lpv3):
    z = np.random.default_rng(10).normal(size=(800, 5))
    fits = [CFNN(m=2, max_epochs=4, seed=s).fit(lpv3, selection(3, 5), z) for s in (3, 3, 4)]
    a, b, c = (f.network_.state_dict() for f in fits)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert fits[0].history_ == fits[1].history_ and fits[0].val_loss_ == fits[1].val_loss_
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_cfnn_training_is_deterministic_whatever_the_caller_s_torch_threads(lpv3):
    z = np.random.default_rng(10).normal(size=(800, 5))
    before = torch.get_num_threads()
    fits = []
    try:
        for threads in (1, 2):       # the caller's setting differs; the fit runs on its own n_threads
            torch.set_num_threads(threads)
            fits.append(CFNN(m=2, max_epochs=4, n_encoder=3, hidden=4, seed=7).fit(lpv3, selection(3, 5), z))
            assert torch.get_num_threads() == threads and not torch.are_deterministic_algorithms_enabled()
    finally:
        torch.set_num_threads(before)
    a, b = (f.network_.state_dict() for f in fits)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert fits[0].history_ == fits[1].history_


@pytest.mark.parametrize("trim_exact, n_encoder", [(True, 2), (False, 2), (True, 3)])
def test_cfnn_starts_exactly_at_pca(lpv3, trim_exact, n_encoder):
    # the epoch-0 network is the PCA reduction of the same split: equal losses up to rounding
    # (the projection is computed in other products), whatever the data's offset
    z = rank_m_data(3, 2, 5, 900, seed=13) + np.random.default_rng(14).normal(scale=0.1, size=(900, 5))
    W1 = selection(3, 5)
    fit = CFNN(m=1, max_epochs=2, n_encoder=n_encoder, hidden=4, trim_exact=trim_exact, seed=0).fit(lpv3, W1, z)
    pca = PCAReduction(m=1, trim_exact=trim_exact).fit(lpv3, W1, z)
    assert fit.history_[0]["val_loss"] == pytest.approx(pca.val_loss_, rel=1e-10)
    assert fit.history_[0]["train_loss"] == pytest.approx(pca.train_loss_, rel=1e-10)
    assert fit.val_loss_ <= fit.history_[0]["val_loss"]          # the best epoch is kept
    with pytest.raises(ConfigError, match="linear path"):
        CFNN(m=1, linear_path=False).fit(lpv3, W1, z)


def test_cfnn_beats_pca_and_its_losses_are_consistent(lpv3):
    z = np.random.default_rng(11).normal(size=(3000, 5))
    W1 = selection(3, 5)
    fit = CFNN(m=1, max_epochs=15, seed=0).fit(lpv3, W1, z)
    pca = PCAReduction(m=1).fit(lpv3, W1, z)
    assert fit.val_loss_ < pca.val_loss_
    assert fit.best_epoch_ >= 1 and fit.val_loss_ < fit.history_[0]["val_loss"]
    assert fit.val_loss_ == min(h["val_loss"] for h in fit.history_)
    # The reduced PolyLPV at the numpy encoder's mu reproduces the validation loss (eq. (13)).
    red = fit.reduce(trajectories=z.reshape(10, 300, 5))
    val = np.sort(np.random.default_rng(0).permutation(3000)[:600])
    rho, w = z[val] @ W1.T, z[val]
    dm = lpv3.matrices(rho) - red.lpv.matrices(red.encoder(z[val]))
    assert np.mean(np.sum(np.einsum("nrc,nc->nr", dm, w) ** 2, axis=1)) == pytest.approx(fit.val_loss_,
                                                                                            rel=1e-9)
    mu = red.encoder(z.reshape(10, 300, 5))
    np.testing.assert_allclose(red.mu_bounds, [[mu.min(), mu.max()]], rtol=1e-12)
    np.testing.assert_allclose(red.dmu_bound, [np.abs(np.diff(mu, axis=1)).max()], rtol=1e-12)


def test_encoder_matches_network(lpv3):
    z = np.random.default_rng(12).normal(size=(400, 5))
    fit = CFNN(m=2, n_encoder=3, hidden=4, init="random", max_epochs=2, seed=0).fit(lpv3, selection(3, 5), z)
    with torch.no_grad():
        mu_t = fit.network_.encode_rho(fit.network_.rho(torch.as_tensor(z))).numpy()
        out = fit.network_(torch.as_tensor(z)).numpy()
    np.testing.assert_allclose(fit.encoder_(z), mu_t, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(out[:, :5], z, atol=0)
    np.testing.assert_allclose(out[:, 5:], fit.encoder_(z) @ fit.W_.T + fit.b_, rtol=1e-12, atol=1e-13)


def test_trajectory_bounds_known_values():
    mu = np.array([[[0.0, 1.0], [0.5, -1.0], [0.2, 0.0]], [[-1.0, 2.0], [-0.9, 2.5], [-1.4, 2.4]]])
    bounds, rate = trajectory_bounds(mu)
    np.testing.assert_allclose(bounds, [[-1.4, 0.5], [-1.0, 2.5]])
    np.testing.assert_allclose(rate, [0.5, 2.0])


def test_bad_inputs_get_clear_errors(lpv3):
    W1 = selection(3, 5)
    z = np.random.default_rng(13).normal(size=(400, 5))
    with pytest.raises(ConfigError, match="m must"):
        CFNN(m=3).fit(lpv3, W1, z)
    with pytest.raises(ConfigError, match="m must"):
        PCAReduction(m=0).fit(lpv3, W1, z)
    bad = z.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        CFNN(m=1).fit(lpv3, W1, bad)
    with pytest.raises(ShapeError, match="minibatch"):
        CFNN(m=1, batch_size=128).fit(lpv3, W1, z[:150])
    with pytest.raises(ShapeError, match="W1 must have shape"):
        CFNN(m=1).fit(lpv3, W1[:, :4], z)
    with pytest.raises(ConfigError, match="not fitted"):
        CFNN(m=1).reduce()
    with pytest.raises(ConfigError, match="not fitted"):
        PCAReduction(m=1).reduce()
    with pytest.raises(ConfigError, match="val_fraction"):
        CFNN(m=1, val_fraction=1.0).fit(lpv3, W1, z)
    with pytest.raises(ConfigError, match="m must"):
        CascadeNet(W1, 3)


def test_encoder_from_state_needs_state_only_scheduling(lpv3):
    z = np.random.default_rng(14).normal(size=(300, 5))
    pca = PCAReduction(m=1).fit(lpv3, selection(3, 5), z)     # rho = the 3 states
    np.testing.assert_allclose(pca.encoder_.from_state(z[:, :3]), pca.encoder_(z), rtol=1e-14)
    W1 = selection(3, 5)
    W1[2, 4] = 1.0                                             # rho_3 reads an input
    with pytest.raises(ConfigError, match="inputs"):
        PCAReduction(m=1).fit(lpv3, W1, z).encoder_.from_state(z[:, :3])


def test_regularised_adam_steps_on_the_whole_objective(lpv3):
    """Adam with weight decay 2 sigma_bar on the data loss == plain Adam on eq. (13)."""
    from pipeline.cfnn.training import regularised_adam

    rng = np.random.default_rng(15)
    rho, w = torch.as_tensor(rng.normal(size=(64, 3))), torch.as_tensor(rng.normal(size=(64, 5)))
    t = TorchPolyLPV(lpv3)
    mono = t.loss_monomials(rho)
    torch.manual_seed(0)
    a = CascadeNet(selection(3, 5), 2)
    b = CascadeNet(selection(3, 5), 2)
    b.load_state_dict(a.state_dict())
    sigma = 0.05
    opt_a, opt_b = regularised_adam(a, lr=1e-2, sigma_bar=sigma), torch.optim.Adam(b.parameters(), lr=1e-2)
    for _ in range(3):
        opt_a.zero_grad()
        t.data_loss(a.decode(a.encode_rho(rho)), w, mono).backward()
        opt_a.step()
        opt_b.zero_grad()
        (t.data_loss(b.decode(b.encode_rho(rho)), w, mono) + sigma * b.weight_norm2()).backward()
        opt_b.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        np.testing.assert_allclose(pa.detach().numpy(), pb.detach().numpy(), rtol=1e-12, atol=1e-14)


def test_trajectories_are_split_whole(lpv3):
    from pipeline.cfnn import prepare_data

    z = np.random.default_rng(16).normal(size=(10, 40, 5))
    d = prepare_data(lpv3, selection(3, 5), z, m=1, val_fraction=0.2, min_train=128, seed=0)
    assert d.val.size == 2 * 40 and d.train.size == 8 * 40
    assert np.intersect1d(d.val, d.train).size == 0
    # Whole flights: each held-out trajectory's 40 samples are all in validation.
    assert np.all(np.bincount(d.val // 40, minlength=10)[np.unique(d.val // 40)] == 40)
    np.testing.assert_array_equal(d.z, z.reshape(-1, 5))


@pytest.mark.parametrize("exact", [True, False])
def test_reduced_model_at_trim_is_the_linearisation_for_every_m(exact):
    """Trim-exact CFNN: A_hat(mu(0)) = A_d and B_hat(mu(0)) = B_d (eq. (9) at trim) for every m."""
    l = 4
    lpv = random_lpv(l, 3, seed=21, density=0.6)
    nx = lpv.nx
    A_d, B_d = lpv.terms[(0,) * l][:nx, :nx], lpv.terms[(0,) * l][:nx, nx:]   # M(0): the linearisation
    W1 = selection(l, nx + lpv.nu + 1)[:, :nx + lpv.nu]
    z = 0.5 * np.random.default_rng(22).normal(size=(600, nx + lpv.nu)) + 0.3   # off-centre data
    errors = []
    for m in range(1, l):
        red = CFNN(m=m, max_epochs=3, trim_exact=exact, seed=0).fit(lpv, W1, z).reduce()
        mu0 = red.encoder(np.zeros((1, nx + lpv.nu)))
        M = red.lpv.matrices(mu0)[0]
        errors.append(max(np.abs(M[:nx, :nx] - A_d).max(), np.abs(M[:nx, nx:] - B_d).max()))
        if exact:
            assert np.all(mu0 == 0.0) and np.all(red.b == 0.0)
    scale = np.abs(lpv.terms[(0,) * l]).max()
    if exact:
        assert max(errors) <= 1e-13 * scale
    else:          # eqs. (11)-(12) unconstrained, trained on data away from trim: not exact there
        assert min(errors) > 1e-6 * scale


def test_runs_are_held_out_whole_by_group(lpv3):
    from pipeline.cfnn import prepare_data

    sizes = [50, 120, 80, 200, 30, 90, 60, 70]
    z = np.random.default_rng(23).normal(size=(sum(sizes), 5))
    groups = np.repeat(np.arange(len(sizes)), sizes)
    d = prepare_data(lpv3, selection(3, 5), z, m=1, val_fraction=0.2, min_train=128, seed=0, groups=groups)
    assert d.split == "runs" and np.intersect1d(d.val, d.train).size == 0
    assert d.val.size + d.train.size == z.shape[0]
    held = np.unique(groups[d.val])
    assert np.intersect1d(held, np.unique(groups[d.train])).size == 0       # no run on both sides
    # runs are added until the validation set holds at least 20 % of the samples, then no more
    assert 0.2 * z.shape[0] <= d.val.size < 0.2 * z.shape[0] + max(sizes[g] for g in held)


def test_training_records_what_ended_it(lpv3):
    z = np.random.default_rng(24).normal(size=(600, 5))
    W1, groups = selection(3, 5), np.repeat(np.arange(6), 100)
    epochs = CFNN(m=1, max_epochs=2, patience=50, seed=0).fit(lpv3, W1, z, groups=groups)
    assert epochs.stopped_ == "epochs" and len(epochs.history_) == 3 and epochs.split_ == "runs"
    # a step too small to change any weight: the validation loss never improves
    early = CFNN(m=1, lr=1e-300, max_epochs=50, patience=3, seed=0).fit(lpv3, W1, z, groups=groups)
    assert early.stopped_ == "early" and len(early.history_) == 4 and early.best_epoch_ == 0
    timed = CFNN(m=1, max_epochs=50, patience=50, max_seconds=0.0, seed=0).fit(lpv3, W1, z)
    assert timed.stopped_ == "time" and len(timed.history_) == 2 and timed.split_ == "samples"


def test_encoder_is_complex_step_safe():
    """The adjoints of the UAS envs differentiate the scheduling mu(z_bar) by complex step: the
    encoder must carry the imaginary part through (a cast to float drops it silently)."""
    from pipeline.cfnn.reduced import Encoder
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(4, 3)), rng.normal(size=4)), (rng.normal(size=(2, 4)), rng.normal(size=2))]
    enc = Encoder(rng.normal(size=(3, 5)), layers, shift=np.zeros(3), scale=np.ones(3), trim_exact=True)
    z, v = rng.normal(size=5), rng.normal(size=5)
    complex_step = enc(z + 1e-30j * v).imag / 1e-30
    central = (enc(z + 1e-6 * v) - enc(z - 1e-6 * v)) / 2e-6
    np.testing.assert_allclose(complex_step, central, rtol=1e-7)
    assert np.all(np.abs(complex_step) > 1e-4)
