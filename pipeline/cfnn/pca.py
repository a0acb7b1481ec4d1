"""The linear baseline: PCA of rho as encoder, with the CFNN's linear decoder form."""

from __future__ import annotations

import time

import numpy as np

from lftgym.errors import ConfigError
from lftgym.polylpv import PolyLPV
from pipeline.cfnn.data import pca_projection, prepare_data
from pipeline.cfnn.reduced import Encoder, ReducedSystem, build_reduced
from pipeline.cfnn.torch_lpv import TorchPolyLPV


class PCAReduction:
    """Scheduling-parameter reduction by principal component analysis of rho.

    Encoder ``mu = V^T (rho - mean)``, decoder ``rho_hat = V mu + mean`` (the decoder form of
    eq. (12)), with ``V`` the ``m`` leading principal directions of the training rho. Its loss is
    the data term of eq. (13), on the same split as the CFNN with the same ``val_fraction`` and
    ``seed``.

    Exact at trim (``trim_exact``, the default, as the CFNN): the same principal directions, the
    projection taken through the operating point, ``rho_hat = V V^T rho`` (``mean_`` = 0), so
    that ``rho_hat`` is 0 at trim and the reduced system equals the linearisation there; it is the
    CFNN's starting point (``CFNN(init="pca")``). ``trim_exact=False``: the classic affine PCA,
    whose ``rho_hat`` at trim is ``(I - V V^T) mean``, not 0.

    Parameters
    ----------
    m : int
        Number of reduced parameters, ``1 <= m < l``.
    val_fraction : float
        Share of samples held out for validation.
    seed : int or None
        Seed of the train/validation split.
    trim_exact : bool
        The projection through the operating point (above); False: through the mean of rho.

    Attributes
    ----------
    mean_, V_ : array
        The decoder's offset (l,): the mean of rho, or 0 when ``trim_exact``; the principal
        directions of the training rho about its mean (l, m).
    train_loss_, val_loss_ : float
        Data loss of eq. (13) on the training and validation samples.
    encoder_ : Encoder
    seconds_ : float
    """

    def __init__(self, *, m: int, val_fraction: float = 0.2, seed: int | None = 0, trim_exact: bool = True) -> None:
        self.m, self.val_fraction, self.seed, self.trim_exact = m, val_fraction, seed, trim_exact

    def fit(self, lpv: PolyLPV, W1, data, *, groups=None) -> PCAReduction:
        """Fit the principal directions on the training samples and evaluate both losses.

        ``groups`` (the run of each sample) holds out whole runs, as :meth:`CFNN.fit`.
        """
        start = time.perf_counter()
        d = prepare_data(lpv, W1, data, m=self.m, val_fraction=self.val_fraction, min_train=self.m + 1,
                         seed=self.seed, groups=groups)
        self.mean_, self.V_ = pca_projection(d.rho[d.train], self.m, trim_exact=self.trim_exact)
        self.lpv_ = lpv
        self.encoder_ = Encoder(W1, [(self.V_.T, np.zeros(self.m))], shift=self.mean_,
                                scale=np.ones(lpv.n_params), activation="linear", nx=lpv.nx)
        torch_lpv = TorchPolyLPV(lpv)
        rho_hat = self.encoder_.from_rho(d.rho) @ self.V_.T + self.mean_
        self.train_loss_ = torch_lpv.mean_data_loss(d.rho[d.train], rho_hat[d.train], d.z[d.train])
        self.val_loss_ = torch_lpv.mean_data_loss(d.rho[d.val], rho_hat[d.val], d.z[d.val])
        self.seconds_ = time.perf_counter() - start
        return self

    def reduce(self, *, trajectories=None, realize: bool = False) -> ReducedSystem:
        """The reduced system ``M(V mu + mean)``; see :func:`~pipeline.cfnn.reduced.build_reduced`."""
        if not hasattr(self, "V_"):
            raise ConfigError("this PCAReduction is not fitted yet: call fit(lpv, W1, data) first")
        return build_reduced(self.lpv_, self.encoder_, self.V_, self.mean_, trajectories=trajectories,
                             realize=realize)
