"""Training the CFNN on eq. (13): Adam, minibatches, early stopping; seeded and deterministic on CPU."""

from __future__ import annotations

import contextlib
import copy
import logging
import time

import numpy as np
import torch

from lftgym.errors import ConfigError
from lftgym.polylpv import PolyLPV
from pipeline.cfnn.data import ReductionData, pca_projection, prepare_data
from pipeline.cfnn.network import CascadeNet
from pipeline.cfnn.reduced import Encoder, ReducedSystem, build_reduced
from pipeline.cfnn.torch_lpv import TorchPolyLPV


log = logging.getLogger("lftgym.pipeline.cfnn")


@contextlib.contextmanager
def _deterministic_torch(n_threads: int):
    """Deterministic kernels, a fixed thread count and a private global RNG state for the block.

    The previous settings and the caller's RNG state are restored afterwards.
    """
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(n_threads)
    torch.use_deterministic_algorithms(True)
    try:
        with torch.random.fork_rng(devices=[]):
            yield
    finally:
        torch.use_deterministic_algorithms(det)
        torch.set_num_threads(threads)


def regularised_adam(net: CascadeNet, *, lr: float, sigma_bar: float) -> torch.optim.Adam:
    """Adam on the data loss whose steps minimise eq. (13) with its regulariser.

    The regulariser ``sigma_bar * sum_k ||W_k||_F^2`` enters through its gradient
    ``2 sigma_bar W_k``, which is Adam's (coupled, L2) weight decay ``2 sigma_bar`` on the weights
    and none on the biases; so each step needs only the data loss's graph.
    """
    return torch.optim.Adam([{"params": net.weights(), "weight_decay": 2.0 * sigma_bar},
                             {"params": net.biases(), "weight_decay": 0.0}], lr=lr, fused=True)


class CFNN:
    """Scheduling-parameter reduction with the cascade feedforward network (Section IV, Fig. 1).

    Trains ``mu = eta(rho)`` and ``rho_hat = W mu + b`` by minimising eq. (13):
    ``mean_i ||(M(rho_i) - M(rho_hat_i)) w_i||^2 + sigma_bar * sum_k ||W_k||_F^2``, with Adam on
    minibatches, the learning rate halved when the validation loss stalls for ``patience // 4``
    epochs, and early stopping on the validation loss (the best epoch's weights are kept, the
    initial network counting as epoch 0). With ``groups`` the validation samples are whole
    held-out runs (flights the network has not seen). Each epoch logs a progress line (logger
    ``lftgym.pipeline.cfnn``, INFO).

    By default (``trim_exact``) the network is exact at trim: ``mu = eta(rho) - eta(0)`` and the
    decoder has no bias, so ``rho_hat = 0`` at the operating point and the reduced system
    ``M_hat(mu) = M(W mu)`` (eq. (9)) equals the linearisation ``M(0) = [A_d B_d; C_d D_d]`` at
    ``mu = 0``, the value of mu at trim (:class:`~pipeline.cfnn.network.CascadeNet`).

    Parameters
    ----------
    m : int
        Number of reduced parameters, ``1 <= m < l``.
    n_encoder : int
        Encoder layers ``n_e`` counting the fixed first layer (the paper: 2, so ``mu = tanh(W2 rho + b2)``).
    hidden : int
        Width of the extra encoder layers when ``n_encoder > 2``.
    sigma_bar : float
        Regularisation strength of eq. (13) (the paper: 1e-6).
    batch_size : int
        Minibatch size (the paper: 128).
    lr : float
        Adam learning rate.
    max_epochs, patience : int
        Epoch budget, and epochs without a better validation loss before stopping.
    val_fraction : float
        Share of samples held out for validation.
    init : {'pca', 'random'}
        ``'pca'`` starts from the PCA reduction exactly: the linear path is the projection onto
        the principal directions, the last tanh layer is zero and the decoder maps back
        (:class:`~pipeline.cfnn.pca.PCAReduction` with the same ``trim_exact`` and split), so the
        epoch-0 network is PCA and, since the best validation epoch is kept, the CFNN's
        validation loss is never above PCA's; ``'random'`` uses torch's default initialisation.
    max_seconds : float or None
        Wall-clock budget; training stops after the epoch that exceeds it.
    trim_exact : bool
        Exact at trim (above); False: eqs. (11)-(12) unconstrained.
    linear_path : bool
        The encoder's linear path beside its tanh layers (:class:`~pipeline.cfnn.network.CascadeNet`);
        ``init='pca'`` needs it.
    n_threads : int
        torch threads during the fit.
    seed : int or None
        Seed of the split, the initialisation and the minibatch order.

    Attributes
    ----------
    network_ : CascadeNet
        The trained network (best validation epoch).
    encoder_ : Encoder
        The encoder as a numpy function of z_bar.
    W_, b_ : array
        Decoder weight (l, m) and bias (l,).
    train_loss_, val_loss_ : float
        Data loss of eq. (13) (without the regularisation) on all training / validation samples.
    objective_ : float
        ``train_loss_`` plus the regularisation: the value of eq. (13).
    history_ : list of dict
        Per epoch: ``epoch``, ``train_loss`` (mean minibatch data loss; at epoch 0, the
        initial network's loss on all training samples), ``val_loss``.
    best_epoch_, seconds_ : int, float
    stopped_ : str
        What ended the training: ``"early"`` (``patience`` epochs without a better validation
        loss), ``"epochs"`` (``max_epochs`` reached) or ``"time"`` (``max_seconds`` exceeded).
    split_ : str
        ``"runs"`` (whole runs held out for validation) or ``"samples"``.

    References
    ----------
    Eqs. (10)-(13) and Fig. 1 of the paper.
    """

    def __init__(self, *, m: int, n_encoder: int = 2, hidden: int = 32, sigma_bar: float = 1e-6,
                 batch_size: int = 128, lr: float = 1e-3, max_epochs: int = 200, patience: int = 20,
                 val_fraction: float = 0.2, init: str = "pca", max_seconds: float | None = None,
                 trim_exact: bool = True, linear_path: bool = True, n_threads: int = 1,
                 seed: int | None = 0) -> None:
        self.m, self.n_encoder, self.hidden = m, n_encoder, hidden
        self.sigma_bar, self.batch_size, self.lr = sigma_bar, batch_size, lr
        self.max_epochs, self.patience, self.val_fraction = max_epochs, patience, val_fraction
        self.init, self.max_seconds, self.n_threads, self.seed = init, max_seconds, n_threads, seed
        self.trim_exact, self.linear_path = trim_exact, linear_path

    def _check_settings(self) -> None:
        if self.init not in ("pca", "random"):
            raise ConfigError(f"init must be 'pca' or 'random', got {self.init!r}")
        if self.init == "pca" and not self.linear_path:
            raise ConfigError("init='pca' needs the linear path (linear_path=True) to hold the projection; "
                              "use init='random' for eq. (11) without it")
        for name in ("batch_size", "max_epochs", "patience", "n_threads"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not self.sigma_bar >= 0 or not self.lr > 0:
            raise ConfigError(f"need sigma_bar >= 0 and lr > 0, got {self.sigma_bar}, {self.lr}")

    def _build(self, d: ReductionData, W1: np.ndarray) -> CascadeNet:
        rho = d.rho[d.train]
        shift, scale = rho.mean(axis=0), rho.std(axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        net = CascadeNet(W1, self.m, n_encoder=self.n_encoder, hidden=self.hidden, shift=shift,
                         scale=scale, trim_exact=self.trim_exact, linear_path=self.linear_path)
        if self.init == "pca":
            # The linear path is the projection L c1 = V^T (rho - shift) and the last tanh layer
            # is zero, so mu = V^T (rho - shift) (V^T rho when trim-exact: the value at rho = 0 is
            # subtracted); the decoder W = V, b = mean + V V^T (shift - mean) maps it back to PCA's
            # rho_hat = V V^T (rho - mean) + mean (mean taken as 0 when trim-exact: the projection
            # through the operating point onto the principal directions). The tanh layer leaves
            # zero with its first step (its gradient there is the linear path's).
            mean, V = pca_projection(rho, self.m, trim_exact=self.trim_exact)
            with torch.no_grad():
                net.linear.weight.copy_(torch.as_tensor(V.T * scale[None, :]))
                net.encoder[-1].weight.zero_()
                net.encoder[-1].bias.zero_()
                net.decoder.weight.copy_(torch.as_tensor(V))
                if net.decoder.bias is not None:
                    net.decoder.bias.copy_(torch.as_tensor(mean + V @ (V.T @ (shift - mean))))
        return net

    def fit(self, lpv: PolyLPV, W1, data, *, groups=None) -> CFNN:
        """Train on samples of z_bar (eq. (13)).

        Parameters
        ----------
        lpv : PolyLPV
            The l-parameter LPV system whose matrix ``M`` enters the loss.
        W1 : array, shape (l, n + nu)
            Fixed first layer, ``rho = W1 z_bar`` (eq. (10)).
        data : array, shape (N, n + nu) or (batch, K, n + nu)
            Samples of ``z_bar = [x_bar; u_bar]`` (e.g. closed-loop trajectories).
        groups : int array (N,), optional
            The run of each sample of a flat ``data``: whole runs are held out for validation
            (:func:`~pipeline.cfnn.data.prepare_data`).
        """
        self._check_settings()
        start = time.perf_counter()
        d = prepare_data(lpv, W1, data, m=self.m, val_fraction=self.val_fraction,
                         min_train=int(self.batch_size), seed=self.seed, groups=groups)
        W1 = np.asarray(W1, dtype=float)
        torch_lpv = TorchPolyLPV(lpv)
        with _deterministic_torch(int(self.n_threads)):
            gen = torch.Generator().manual_seed(0 if self.seed is None else int(self.seed))
            torch.manual_seed(int(torch.randint(2**62, (1,), generator=gen)))   # nn.Linear init
            net = self._build(d, W1)
            rho_t, z_t = torch.as_tensor(d.rho[d.train]), torch.as_tensor(d.z[d.train])
            # Everything a minibatch needs that the weights do not change, in one table, so that
            # one index operation draws a batch: standardised rho, monomials of rho, and w.
            l, n_mono = rho_t.shape[1], torch_lpv.n_loss_terms
            table = torch.cat([net.standardize(rho_t), torch_lpv.loss_monomials(rho_t), z_t], dim=1)
            rho_v, z_v = torch.as_tensor(d.rho[d.val]), torch.as_tensor(d.z[d.val])
            opt = regularised_adam(net, lr=float(self.lr), sigma_bar=float(self.sigma_bar))
            plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(
                opt, factor=0.5, patience=max(1, int(self.patience) // 4))
            best = self._loss(net, torch_lpv, rho_v, z_v)
            history = [{"epoch": 0, "train_loss": self._loss(net, torch_lpv, rho_t, z_t), "val_loss": best}]
            best_state, best_epoch, stall = copy.deepcopy(net.state_dict()), 0, 0
            n, bs = rho_t.shape[0], int(self.batch_size)
            stopped = "epochs"
            for epoch in range(1, int(self.max_epochs) + 1):
                order = torch.randperm(n, generator=gen)
                total = 0.0
                for i in range(0, n - bs + 1, bs):            # the last partial batch is left out
                    batch = table[order[i:i + bs]]
                    rho_hat = net.decode(net.encode_standardized(batch[:, :l]))
                    data_loss = torch_lpv.data_loss(rho_hat, batch[:, l + n_mono:],
                                                    batch[:, l:l + n_mono])
                    opt.zero_grad(set_to_none=True)
                    data_loss.backward()
                    opt.step()
                    total += float(data_loss.detach()) * bs
                val = self._loss(net, torch_lpv, rho_v, z_v)
                history.append({"epoch": epoch, "train_loss": total / (n - n % bs), "val_loss": val})
                plateau.step(val)
                if val < best:
                    best, best_state, best_epoch, stall = val, copy.deepcopy(net.state_dict()), epoch, 0
                else:
                    stall += 1
                elapsed = time.perf_counter() - start
                log.info("cfnn m=%d epoch %d/%d: train %.4g, val %.4g (best %.4g at epoch %d), lr %.2g, %.1f s",
                         self.m, epoch, int(self.max_epochs), history[-1]["train_loss"], val, best, best_epoch,
                         opt.param_groups[0]["lr"], elapsed)
                if stall >= int(self.patience):
                    stopped = "early"
                    break
                if self.max_seconds is not None and elapsed > self.max_seconds:
                    stopped = "time"
                    break
            net.load_state_dict(best_state)
            self.train_loss_ = self._loss(net, torch_lpv, rho_t, z_t)
            self.val_loss_ = best
            with torch.no_grad():
                self.objective_ = self.train_loss_ + self.sigma_bar * float(net.weight_norm2())
        self.network_, self.lpv_, self.history_, self.best_epoch_ = net, lpv, history, best_epoch
        self.stopped_, self.split_ = stopped, d.split
        self.encoder_ = Encoder(W1, net.numpy_layers(), shift=net.shift.numpy(), scale=net.scale.numpy(),
                                nx=lpv.nx, trim_exact=net.trim_exact, linear=net.numpy_linear())
        self.W_ = net.decoder.weight.detach().numpy().copy()
        self.b_ = net.decoder_bias()
        self.seconds_ = time.perf_counter() - start
        return self

    @staticmethod
    def _loss(net: CascadeNet, torch_lpv: TorchPolyLPV, rho: torch.Tensor, z: torch.Tensor) -> float:
        with torch.no_grad():
            return torch_lpv.mean_data_loss(rho, net.decode(net.encode_rho(rho)), z)

    def reduce(self, *, trajectories=None, realize: bool = False) -> ReducedSystem:
        """The reduced system ``M(W mu + b)``; see :func:`~pipeline.cfnn.reduced.build_reduced`."""
        if not hasattr(self, "network_"):
            raise ConfigError("this CFNN is not fitted yet: call fit(lpv, W1, data) first")
        return build_reduced(self.lpv_, self.encoder_, self.W_, self.b_, trajectories=trajectories,
                             realize=realize)
