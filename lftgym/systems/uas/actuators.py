"""First-order actuator lags with position and rate limits: elevator, aileron, rudder, throttle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftgym.backend import array_namespace
from lftgym.errors import ConfigError
from lftgym.statespace import StateSpace

_DEG = np.pi / 180.0


@dataclass(frozen=True, kw_only=True, eq=False)
class Actuators:
    """Servo and throttle dynamics ``tau_i position_i' = command_i - position_i``, with limits.

    Order of the channels: ``[elevator, aileron, rudder, throttle]`` (rad, rad, rad, fraction).
    Beard & McLain's Aerosonde model has no actuator dynamics; the defaults are typical of the
    hobby-grade servos and electric drives of small UAS: control surfaces with a time constant of
    0.05 s (bandwidth 20 rad/s), deflections of +-25 deg and a rate limit of 200 deg/s (hobby
    servos are rated at 0.1-0.2 s per 60 deg without load, 300-600 deg/s; 200 deg/s allows for
    the aerodynamic hinge load); throttle (motor and speed controller) with a
    time constant of 0.1 s, range [0, 1] and a rate limit of 2 per second (idle to full in 0.5 s).
    These are modelling assumptions, not measurements of a particular airframe.

    Parameters
    ----------
    time_constants, lower, upper, rate_limits : sequence of 4 floats
        Time constants (s), position limits, rate limits (units per second).
    """

    time_constants: tuple[float, ...] = (0.05, 0.05, 0.05, 0.1)
    lower: tuple[float, ...] = (-25 * _DEG, -25 * _DEG, -25 * _DEG, 0.0)
    upper: tuple[float, ...] = (25 * _DEG, 25 * _DEG, 25 * _DEG, 1.0)
    rate_limits: tuple[float, ...] = (200 * _DEG, 200 * _DEG, 200 * _DEG, 2.0)

    def __post_init__(self) -> None:
        for name in ("time_constants", "lower", "upper", "rate_limits"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (4,) or not np.all(np.isfinite(value)):
                raise ConfigError(f"Actuators.{name} must be 4 finite numbers "
                                  f"[elevator, aileron, rudder, throttle], got {getattr(self, name)!r}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.time_constants <= 0) or np.any(self.rate_limits <= 0):
            raise ConfigError("actuator time constants and rate limits must be positive, got "
                              f"{self.time_constants} and {self.rate_limits}")
        if np.any(self.lower >= self.upper):
            raise ConfigError(f"actuator lower limits {self.lower} must be below the upper limits {self.upper}")

    def step(self, position, command, dt: float) -> np.ndarray:
        """Advance a batch of actuator positions by ``dt`` with the command held.

        The command is first clipped to the position limits; the unsaturated lag is advanced
        exactly, ``p + (1 - e^{-dt/tau}) (command - p)``; the increment is then clipped to
        ``+-rate_limit * dt`` and the position to the limits. Backend-generic (numpy or JAX).

        Parameters
        ----------
        position, command : arrays, shape (..., 4)
        dt : float
            Time step (s).

        Returns
        -------
        array, shape broadcast(...) + (4,)
        """
        xp = array_namespace(position, command)
        target = xp.clip(command, self.lower, self.upper)
        gain = -np.expm1(-dt / self.time_constants)
        max_step = self.rate_limits * dt
        new = position + xp.clip(gain * (target - position), -max_step, max_step)
        return xp.clip(new, self.lower, self.upper)

    def linear(self, dt: float | None) -> StateSpace:
        """The unsaturated lags as a state space: inputs the commands, outputs the positions.

        ``dt=None`` gives the continuous model ``A = -diag(1/tau)``, ``B = diag(1/tau)``; a
        positive ``dt`` its exact discretisation ``A_d = diag(e^{-dt/tau})``, ``B_d = I - A_d``
        (the same map as :meth:`step` without limits).
        """
        eye = np.eye(4)
        if dt is None:
            rate = 1.0 / self.time_constants
            return StateSpace(-np.diag(rate), np.diag(rate), eye, np.zeros((4, 4)))
        if not dt > 0:
            raise ConfigError(f"the sample time must be positive, got {dt}")
        decay = np.exp(-dt / self.time_constants)
        return StateSpace(np.diag(decay), np.diag(1.0 - decay), eye, np.zeros((4, 4)), dt)
