"""The training data of a parameter reduction: checked samples of z_bar, rho = W1 z_bar, and a split."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.errors import ConfigError, ShapeError
from lftgym.polylpv import PolyLPV


@dataclass(frozen=True)
class ReductionData:
    """Samples ``w = z_bar`` with their scheduling parameters and a train/validation split.

    Attributes
    ----------
    z : array, shape (N, n + nu)
        The data set Xi of the paper (samples as rows).
    rho : array, shape (N, l)
        ``W1 w`` for each sample, eq. (10).
    train, val : int arrays
        Row indices of the training and validation samples.
    split : str
        ``"runs"`` (whole trajectories held out) or ``"samples"``.
    """

    z: np.ndarray
    rho: np.ndarray
    train: np.ndarray
    val: np.ndarray
    split: str = "samples"


def check_reduction_inputs(lpv: PolyLPV, W1, m: int) -> np.ndarray:
    """Validate the LPV system, the fixed layer ``W1`` and ``m``; return ``W1`` as an array."""
    if not isinstance(lpv, PolyLPV):
        raise ShapeError(f"lpv must be a lftgym.PolyLPV, got {type(lpv).__name__}")
    W1 = as_finite_array(W1, "W1", ndim=2)
    l, width = lpv.n_params, lpv.nx + lpv.nu
    if W1.shape != (l, width):
        raise ShapeError(f"W1 must have shape (l, n + nu) = ({l}, {width}) to map z_bar = [x; u] "
                         f"to the {l} scheduling parameters, got {W1.shape}")
    if not isinstance(m, (int, np.integer)) or not 1 <= m < l:
        raise ConfigError(f"m must be an integer with 1 <= m < l = {l} (a reduction needs fewer "
                          f"parameters than the LPV system's {l}), got m = {m!r}")
    return W1


def prepare_data(lpv: PolyLPV, W1, data, *, m: int, val_fraction: float, min_train: int,
                 seed: int | None, groups=None) -> ReductionData:
    """Check and split the data set for a reduction to ``m`` parameters.

    Parameters
    ----------
    lpv : PolyLPV
        The l-parameter system, acting on ``[x; u]``.
    W1 : array, shape (l, n + nu)
        Fixed first layer, ``rho = W1 z_bar``.
    data : array, shape (N, n + nu) or (batch, K, n + nu)
        Samples of ``z_bar = [x_bar; u_bar]``, or ``batch`` trajectories of ``K`` samples.
    m : int
        Number of reduced parameters.
    val_fraction : float
        Share held out for validation, in (0, 1): of the samples, or, for trajectories (with at
        least two), of the whole trajectories, so that validation measures the loss on flights
        the network has not seen.
    min_train : int
        Least number of training samples (e.g. one minibatch).
    seed : int or None
        Seed of the random split.
    groups : int array (N,), optional
        The run each sample of a flat ``data`` (N, n + nu) belongs to (runs of any lengths). With
        at least two runs, whole runs are held out: in a random order, runs are moved to the
        validation set until it holds ``val_fraction`` of the samples (at least one run, and
        one run is always left for training).
    """
    W1 = check_reduction_inputs(lpv, W1, m)
    z = as_finite_array(data, "data (samples of z_bar = [x_bar; u_bar])", last_dim=W1.shape[1])
    if not 0.0 < float(val_fraction) < 1.0:
        raise ConfigError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    if groups is not None:
        labels = np.asarray(groups).reshape(-1)
        if z.ndim != 2 or labels.shape != (z.shape[0],):
            raise ShapeError(f"groups must give one run label per sample of data (N, n + nu), got "
                             f"{labels.shape} labels for data of shape {z.shape}")
        runs = np.unique(labels)
        if runs.size >= 2:
            return _split_runs(z, z @ W1.T, labels, runs, float(val_fraction), min_train, seed)
    groups, per_group = (z.shape[0], z.shape[1]) if z.ndim == 3 and z.shape[0] >= 2 else (None, 1)
    z = z.reshape(-1, W1.shape[1])
    units = groups if groups is not None else z.shape[0]
    n_val = min(max(1, int(round(float(val_fraction) * units))), units - 1)
    n_train = (units - n_val) * per_group
    if n_train < min_train:
        raise ShapeError(f"the data set has {z.shape[0]} samples, {n_train} for training after holding "
                         f"out {z.shape[0] - n_train} for validation: fewer than {min_train} (one "
                         f"minibatch); pass more samples or a smaller batch_size")
    order = np.random.default_rng(seed).permutation(units)
    val, train = np.sort(order[:n_val]), np.sort(order[n_val:])
    if groups is not None:                          # trajectory indices -> sample indices
        steps = np.arange(per_group)
        val, train = (val[:, None] * per_group + steps).ravel(), (train[:, None] * per_group + steps).ravel()
    return ReductionData(z, z @ W1.T, train, val, "samples" if groups is None else "runs")


def _split_runs(z: np.ndarray, rho: np.ndarray, labels: np.ndarray, runs: np.ndarray, val_fraction: float,
                min_train: int, seed: int | None) -> ReductionData:
    """Hold out whole runs (see :func:`prepare_data`'s ``groups``)."""
    if not 0.0 < val_fraction < 1.0:
        raise ConfigError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(runs)
    sizes = np.array([np.count_nonzero(labels == r) for r in order])
    n_val = int(np.searchsorted(np.cumsum(sizes), val_fraction * labels.size)) + 1
    n_val = min(max(1, n_val), runs.size - 1)
    held = np.isin(labels, order[:n_val])
    val, train = np.flatnonzero(held), np.flatnonzero(~held)
    if train.size < min_train:
        raise ShapeError(f"the data set has {labels.size} samples, {train.size} for training after holding "
                         f"out {n_val} of {runs.size} runs for validation: fewer than {min_train} (one "
                         f"minibatch); pass more runs or a smaller batch_size")
    return ReductionData(z, rho, train, val, "runs")


def principal_axes(rho: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of rho and its ``m`` leading principal directions ``V`` (l, m), orthonormal columns."""
    mean = rho.mean(axis=0)
    _, _, vt = np.linalg.svd(rho - mean, full_matrices=False)
    V = vt[:m].T
    # A deterministic sign: the largest entry of each direction is positive.
    return mean, V * np.sign(V[np.abs(V).argmax(axis=0), np.arange(m)])


def pca_projection(rho: np.ndarray, m: int, *, trim_exact: bool) -> tuple[np.ndarray, np.ndarray]:
    """PCA's reconstruction ``rho_hat = V V^T (rho - offset) + offset``: ``(offset, V)``.

    ``V`` holds the ``m`` leading principal directions of ``rho`` (:func:`principal_axes`); the
    offset is the mean of rho, or 0 with ``trim_exact`` (the projection through the operating
    point, so that ``rho_hat = 0`` at trim).
    """
    mean, V = principal_axes(rho, m)
    return (np.zeros_like(mean) if trim_exact else mean), V
