"""Sensor noise scales of the UAS (mavsim sensor parameters), for the closed loop's noise channels."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lftgym.errors import ConfigError
from lftgym.systems.uas.params import AEROSONDE

_GYRO = ("p", "q", "r")
_ACCEL = ("ax", "ay", "az")
_GPS_NE = ("pn", "pe")
_HEIGHT = ("h", "pd")


@dataclass(frozen=True, kw_only=True)
class SensorNoise:
    """Standard deviations of the measurement noise (Beard & McLain, ch. 7; mavsim ``sensor_parameters``).

    Parameters
    ----------
    gyro : float
        Rate-gyro sigma (rad/s); default 0.13 deg/s.
    accel : float
        Accelerometer sigma (m/s^2); default 0.0025 g.
    gps_ne : float
        GPS north/east sigma (m); default 0.01 m.
    gps_height : float
        GPS height sigma (m); default 0.03 m.
    diff_pressure : float
        Differential-pressure sigma (Pa); default 2 Pa.
    rho : float
        Air density (kg/m^3) for the airspeed sigma ``diff_pressure / (rho Va)``, the
        linearisation of ``Va = sqrt(2 dp / rho)``.
    """

    gyro: float = np.radians(0.13)
    accel: float = 0.0025 * 9.81
    gps_ne: float = 0.01
    gps_height: float = 0.03
    diff_pressure: float = 2.0
    rho: float = AEROSONDE.rho

    def __post_init__(self) -> None:
        for name in ("gyro", "accel", "gps_ne", "gps_height", "diff_pressure", "rho"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"SensorNoise.{name} must be a finite non-negative number, got {value!r}")

    def std(self, channels: Sequence[str], airspeed: float = 25.0) -> np.ndarray:
        """Standard deviations for measured channels, in order.

        Channel names: ``p, q, r`` (gyros), ``ax, ay, az`` (accelerometers), ``pn, pe`` (GPS),
        ``h`` or ``pd`` (height), ``Va`` (airspeed from differential pressure, sigma
        ``diff_pressure / (rho * airspeed)``).
        """
        if not (np.isfinite(airspeed) and airspeed > 0):
            raise ConfigError(f"the airspeed must be positive (m/s), got {airspeed!r}")
        table = {**dict.fromkeys(_GYRO, self.gyro), **dict.fromkeys(_ACCEL, self.accel),
                 **dict.fromkeys(_GPS_NE, self.gps_ne), **dict.fromkeys(_HEIGHT, self.gps_height),
                 "Va": self.diff_pressure / (self.rho * airspeed)}
        unknown = [c for c in channels if c not in table]
        if unknown:
            raise ConfigError(f"unknown sensor channel(s) {unknown}; known: {list(table)}")
        return np.array([table[c] for c in channels], dtype=float)
