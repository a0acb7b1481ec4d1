"""The nonlinear time-invariant system of the paper's eq. (3): x' = f(x, u), y = h(x, u)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.errors import ShapeError

ArrayFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]


class NonlinearSystem:
    """A continuous-time nonlinear system with named states, inputs and outputs.

    ``f(x, u)`` and ``h(x, u)`` take arrays with any leading batch shape, ``(..., n)`` and
    ``(..., nu)``, and return ``(..., n)`` and ``(..., ny)``. Functions written with numpy
    ufuncs that accept complex numbers allow complex-step linearisation.

    Parameters
    ----------
    f : callable
        State derivative, eq. (3a).
    state_names, input_names : sequence of str
        Names of the states and inputs, in order.
    h : callable, optional
        Output map, eq. (3b). Default: the state (y = x).
    output_names : sequence of str, optional
        Names of the outputs. Default: the state names when ``h`` is the identity.
    name : str
        A label for reports.

    References
    ----------
    Sinha, Muniraj, Farhood, "LFT Representation of a Class of Nonlinear Systems: A Data-Driven
    Approach", eq. (3).
    """

    def __init__(self, *, f: ArrayFunction, state_names: Sequence[str], input_names: Sequence[str],
                 h: ArrayFunction | None = None, output_names: Sequence[str] | None = None,
                 name: str = "system") -> None:
        self.state_names = tuple(state_names)
        self.input_names = tuple(input_names)
        for label, names in (("state_names", self.state_names), ("input_names", self.input_names)):
            if len(set(names)) != len(names):
                raise ShapeError(f"{label} contains duplicates: {names}")
        self._f = f
        self.output_is_state = h is None
        self._h = h if h is not None else (lambda x, u: x)
        if output_names is None:
            if h is not None:
                raise ShapeError("output_names are required when an output map h is given")
            output_names = self.state_names
        self.output_names = tuple(output_names)
        self.name = name

    @property
    def n(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return len(self.input_names)

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return len(self.output_names)

    @property
    def variable_names(self) -> tuple[str, ...]:
        """Names of z = [x; u], the variables of the polynomial models."""
        return self.state_names + self.input_names

    def f(self, x, u) -> np.ndarray:
        """State derivative f(x, u) over any leading batch shape."""
        return self._f(x, u)

    def h(self, x, u) -> np.ndarray:
        """Output h(x, u) over any leading batch shape."""
        return self._h(x, u)

    def check_point(self, x, u) -> tuple[np.ndarray, np.ndarray]:
        """Validate a (batch of) state and input; returns them as float arrays."""
        x = as_finite_array(x, "x", last_dim=self.n)
        u = as_finite_array(u, "u", last_dim=self.nu)
        return x, u

    def state_index(self, names: Sequence[str]) -> list[int]:
        """Indices of the named states in z = [x; u]; raises on unknown names."""
        lookup = {name: i for i, name in enumerate(self.variable_names)}
        unknown = [name for name in names if name not in lookup]
        if unknown:
            raise ShapeError(f"unknown variable name(s) {unknown}; known: {list(self.variable_names)}")
        return [lookup[name] for name in names]

    def __repr__(self) -> str:
        return f"NonlinearSystem(name={self.name!r}, n={self.n}, nu={self.nu}, ny={self.ny})"
