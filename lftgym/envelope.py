"""The envelope H of the paper: a named hyperrectangle in which a model is to be valid."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lftgym._checks import as_finite_array, check_number
from lftgym.errors import ConfigError, EnvelopeError


class Envelope:
    """A named hyperrectangle ``{z : lower <= z <= upper}``.

    Points are arrays whose last axis runs over the envelope's variables in the order of
    :attr:`names`; :meth:`select` extracts those columns from an array labelled by other names.

    Parameters
    ----------
    bounds : mapping of str to (float, float)
        Variable name to ``(lower, upper)``, in the order the envelope should keep.
    """

    def __init__(self, bounds: Mapping[str, Sequence[float]]) -> None:
        if not isinstance(bounds, Mapping):
            raise EnvelopeError(f"an envelope is built from a mapping name -> (lower, upper), got "
                                f"{type(bounds).__name__} {bounds!r:.40}")
        if not bounds:
            raise EnvelopeError("an envelope needs at least one variable")
        names, lower, upper = [], [], []
        for name, pair in bounds.items():
            if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence | np.ndarray) or len(pair) != 2:
                raise EnvelopeError(f"bounds of {name!r} must be a (lower, upper) pair, got {pair!r}")
            try:
                lo, hi = (check_number(v, f"the {side} bound of {name!r}") for v, side in zip(pair, ("lower", "upper")))
            except ConfigError as exc:
                raise EnvelopeError(str(exc)) from exc
            if lo > hi:
                raise EnvelopeError(f"lower bound {lo} of {name!r} exceeds its upper bound {hi}; "
                                    "swap them")
            names.append(str(name))
            lower.append(lo)
            upper.append(hi)
        self.names = tuple(names)
        self.lower = np.array(lower)
        self.upper = np.array(upper)

    @classmethod
    def from_arrays(cls, names: Sequence[str], lower, upper) -> Envelope:
        """Build an envelope from a list of names and two arrays of bounds."""
        lower, upper = np.ravel(lower), np.ravel(upper)
        if not len(names) == lower.size == upper.size:
            raise EnvelopeError(f"{len(names)} names but {lower.size} lower and {upper.size} upper bounds")
        return cls({n: (lo, hi) for n, lo, hi in zip(names, lower, upper)})

    @property
    def dim(self) -> int:
        """Number of variables."""
        return len(self.names)

    @property
    def center(self) -> np.ndarray:
        """Midpoint of the box."""
        return 0.5 * (self.lower + self.upper)

    @property
    def width(self) -> np.ndarray:
        """Side lengths of the box."""
        return self.upper - self.lower

    def bounds(self) -> dict[str, tuple[float, float]]:
        """The bounds as a mapping name -> (lower, upper)."""
        return {n: (float(lo), float(hi)) for n, lo, hi in zip(self.names, self.lower, self.upper)}

    def index(self, names: Sequence[str]) -> list[int]:
        """Positions of ``names`` among the envelope's variables."""
        lookup = {n: i for i, n in enumerate(self.names)}
        unknown = [n for n in names if n not in lookup]
        if unknown:
            raise EnvelopeError(f"unknown variable(s) {unknown}; the envelope has {list(self.names)}")
        return [lookup[n] for n in names]

    def subset(self, names: Sequence[str]) -> Envelope:
        """The envelope restricted to ``names`` (in that order)."""
        idx = self.index(names)
        return Envelope({self.names[i]: (self.lower[i], self.upper[i]) for i in idx})

    def select(self, points, names: Sequence[str]) -> np.ndarray:
        """Columns of ``points`` (last axis labelled by ``names``) in the envelope's order."""
        lookup = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.names if n not in lookup]
        if missing:
            raise EnvelopeError(f"points lack the envelope variable(s) {missing}")
        points = np.asarray(points)
        if points.shape[-1] != len(names):
            raise EnvelopeError(f"points have {points.shape[-1]} columns but {len(names)} names")
        return points[..., [lookup[n] for n in self.names]]

    def _points(self, points) -> np.ndarray:
        return as_finite_array(points, "points", last_dim=self.dim)

    def contains(self, points, *, tol: float = 0.0) -> np.ndarray:
        """Whether each point lies in the box (to an absolute tolerance ``tol``)."""
        p = self._points(points)
        return np.all((p >= self.lower - tol) & (p <= self.upper + tol), axis=-1)

    def normalise(self, points) -> np.ndarray:
        """Map the box affinely onto the unit cube [0, 1]^dim (zero-width sides map to 0.5)."""
        p = self._points(points)
        width = np.where(self.width > 0, self.width, 1.0)
        return np.where(self.width > 0, (p - self.lower) / width, 0.5)

    def denormalise(self, unit) -> np.ndarray:
        """Inverse of :meth:`normalise`."""
        return self.lower + self._points(unit) * self.width

    def clip(self, points) -> np.ndarray:
        """Project points onto the box."""
        return np.clip(self._points(points), self.lower, self.upper)

    def halton(self, n: int, *, seed: int | None = None, scramble: bool = True) -> np.ndarray:
        """``n`` Halton points in the box (scrambled and seeded by default), shape ``(n, dim)``."""
        if int(n) < 1:
            raise EnvelopeError(f"the number of samples must be at least 1, got {n}")
        from scipy.stats import qmc     # here, not at import: scipy.stats takes ~1 s to import

        unit = qmc.Halton(d=self.dim, scramble=scramble, seed=seed).random(int(n))
        return self.lower + unit * self.width

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}: [{lo:g}, {hi:g}]" for n, lo, hi in zip(self.names, self.lower, self.upper))
        return f"Envelope({inner})"
