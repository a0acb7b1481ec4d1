"""Input checks shared by the public entry points (not used inside hot loops)."""

from __future__ import annotations

import numpy as np

from lftgym.errors import ShapeError


def as_finite_array(value, name: str, *, last_dim: int | None = None, ndim: int | None = None,
                    dtype=float) -> np.ndarray:
    """Return ``value`` as an array, raising :class:`ShapeError` on NaN/inf or a wrong shape.

    Parameters
    ----------
    value : array_like
        The input.
    name : str
        Its name, used in the error message.
    last_dim : int, optional
        Required size of the last axis.
    ndim : int, optional
        Required number of dimensions.
    """
    arr = np.asarray(value, dtype=dtype)
    if ndim is not None and arr.ndim != ndim:
        raise ShapeError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise ShapeError(f"{name} must have last dimension {last_dim}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ShapeError(f"{name} contains {bad} NaN or inf value(s); pass finite numbers")
    return arr
