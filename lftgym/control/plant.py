"""The plant of a state-feedback design, split into exogenous inputs, controls and performance outputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftgym.errors import ShapeError
from lftgym.statespace import StateSpace


def check_discrete(system: StateSpace, what: str) -> None:
    """Raise :class:`ShapeError` unless ``system`` is a discrete :class:`StateSpace`."""
    if not isinstance(system, StateSpace):
        raise ShapeError(f"{what} must be a StateSpace, got {type(system).__name__}")
    if system.dt is None:
        raise ShapeError(f"{what} must be discrete (dt set); call discretize(dt) first")


@dataclass(frozen=True)
class FeedbackPlant:
    """``x(k+1) = A x + B1 w + B2 u``, ``z = C1 x + D11 w + D12 u`` (``w`` exogenous, ``u`` controls)."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D11: np.ndarray
    D12: np.ndarray

    @classmethod
    def split(cls, plant: StateSpace, n_control: int) -> FeedbackPlant:
        """Split a discrete plant whose last ``n_control`` inputs are the controls."""
        check_discrete(plant, "plant")
        if not 0 < n_control < plant.nu:
            raise ShapeError(f"n_control must lie in 1..{plant.nu - 1} (the plant has {plant.nu} "
                             f"inputs, exogenous first), got {n_control}")
        nw = plant.nu - n_control
        return cls(plant.A, plant.B[:, :nw], plant.B[:, nw:], plant.C, plant.D[:, :nw], plant.D[:, nw:])

    @property
    def n_disturbance(self) -> int:
        """Number of exogenous inputs ``w``."""
        return self.B1.shape[1]

    def closed_loop(self, K: np.ndarray, dt: float) -> StateSpace:
        """The loop closed by ``u = K x``: ``(A + B2 K, B1, C1 + D12 K, D11)``."""
        return StateSpace(self.A + self.B2 @ K, self.B1, self.C1 + self.D12 @ K, self.D11, dt)
