"""Small nonlinear systems with input, each with an envelope and an operating point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftgym.envelope import Envelope
from lftgym.system import NonlinearSystem


@dataclass(frozen=True)
class SmallSystem:
    """A nonlinear system together with its envelope and equilibrium (x0, u0)."""

    system: NonlinearSystem
    envelope: Envelope
    x0: np.ndarray
    u0: np.ndarray


def pendulum(*, damping: float = 0.5, omega0: float = 2.0, gain: float = 1.0) -> SmallSystem:
    """Damped pendulum ``theta'' = -omega0^2 sin(theta) - c theta' + b u`` about the bottom."""

    def f(x, u):
        theta, rate = x[..., 0], x[..., 1]
        return np.stack([rate, -omega0**2 * np.sin(theta) - damping * rate + gain * u[..., 0]], axis=-1)

    system = NonlinearSystem(f=f, state_names=("theta", "rate"), input_names=("torque",), name="pendulum")
    envelope = Envelope({"theta": (-1.2, 1.2), "rate": (-3.0, 3.0), "torque": (-2.0, 2.0)})
    return SmallSystem(system, envelope, np.zeros(2), np.zeros(1))


def duffing(*, damping: float = 0.3, stiffness: float = 1.0, cubic: float = 1.0) -> SmallSystem:
    """Duffing oscillator with input ``q'' = -c q' - k q - a q^3 + u``."""

    def f(x, u):
        q, rate = x[..., 0], x[..., 1]
        return np.stack([rate, -damping * rate - stiffness * q - cubic * q**3 + u[..., 0]], axis=-1)

    system = NonlinearSystem(f=f, state_names=("q", "rate"), input_names=("force",), name="duffing")
    envelope = Envelope({"q": (-1.5, 1.5), "rate": (-2.0, 2.0), "force": (-2.0, 2.0)})
    return SmallSystem(system, envelope, np.zeros(2), np.zeros(1))


def academic() -> SmallSystem:
    """Two-state academic system ``x1' = -x1 + x2^2 + u``, ``x2' = -2 x2 + x1 x2``; output ``x1 + x2^2``.

    It has a polynomial right-hand side (so a degree-2 PNLSS model is exact), a nonlinear output
    and a variable (x1) that enters each monomial at most linearly.
    """

    def f(x, u):
        x1, x2 = x[..., 0], x[..., 1]
        return np.stack([-x1 + x2**2 + u[..., 0], -2.0 * x2 + x1 * x2], axis=-1)

    def h(x, u):
        return (x[..., 0] + x[..., 1] ** 2)[..., None]

    system = NonlinearSystem(f=f, h=h, state_names=("x1", "x2"), input_names=("u",),
                             output_names=("y",), name="academic")
    envelope = Envelope({"x1": (-1.0, 1.0), "x2": (-1.0, 1.0), "u": (-1.0, 1.0)})
    return SmallSystem(system, envelope, np.zeros(2), np.zeros(1))


def saturated(*, damping: float = 0.2, stiffness: float = 1.0, cubic: float = 0.5, gain: float = 1.0,
              limit: float = 1.0) -> SmallSystem:
    """Oscillator driven through an actuator that saturates: ``q'' = -c q' - k q - a q^3 + b sat(u)``.

    ``sat(u) = clip(u, -limit, limit)``. Its linearisation at rest is blind to both the saturation
    and the cubic spring, so the error against it appears only for inputs beyond ``limit`` or large
    excursions. A black box for the falsifiers that need an adjoint (``lftgym.envs.family`` hides
    the complex-step adjoint of its pair: a kink is not differentiable).
    """

    def f(x, u):
        q, rate = x[..., 0], x[..., 1]
        force = gain * np.clip(u[..., 0], -limit, limit)
        return np.stack([rate, -damping * rate - stiffness * q - cubic * q**3 + force], axis=-1)

    system = NonlinearSystem(f=f, state_names=("q", "rate"), input_names=("force",), name="saturated")
    envelope = Envelope({"q": (-2.0, 2.0), "rate": (-3.0, 3.0), "force": (-2.0, 2.0)})
    return SmallSystem(system, envelope, np.zeros(2), np.zeros(1))
