"""Propeller and DC motor of the Aerosonde: thrust and torque from airspeed and throttle."""

from __future__ import annotations

import numpy as np

from lftgym.backend import array_namespace
from lftgym.systems.uas.params import AEROSONDE, AerosondeParams


def propeller(airspeed, throttle, params: AerosondeParams = AEROSONDE) -> tuple[np.ndarray, np.ndarray]:
    """Thrust and torque of the propeller driven by the DC motor (McLain's model).

    The propeller speed ``Omega`` is the positive root of the torque balance between motor and
    propeller, ``a Omega^2 + b Omega + c = 0`` with
    ``a = C_Q0 rho D^5 / (2 pi)^2``,
    ``b = C_Q1 rho D^4 Va / (2 pi) + K_Q K_V / R``,
    ``c = C_Q2 rho D^3 Va^2 - K_Q V_in / R + K_Q i_0`` and ``V_in = V_max delta_t``;
    then ``J = 2 pi Va / (Omega D)``, ``C_T(J)`` and ``C_Q(J)`` are quadratics, ``n = Omega / 2 pi``,
    ``T = rho n^2 D^4 C_T`` (along body x) and ``Q = rho n^2 D^5 C_Q``.

    Vectorised and complex-step safe (``sqrt`` of a discriminant with positive real part).

    Parameters
    ----------
    airspeed : array_like
        Airspeed Va (m/s), positive.
    throttle : array_like
        Throttle delta_t in [0, 1]; broadcast against ``airspeed``.
    params : AerosondeParams

    Returns
    -------
    thrust, torque : arrays of the broadcast shape (N, N m).

    References
    ----------
    Beard & McLain, *Small Unmanned Aircraft*, supplement to chapter 4 (propeller thrust and
    torque, section 4.3 of the 2nd-edition notes), as in the mavsim simulator.
    """
    va = airspeed
    rho, dia = params.rho, params.D_prop
    two_pi = 2.0 * np.pi
    a = params.C_Q0 * rho * dia**5 / two_pi**2
    b = (params.C_Q1 * rho * dia**4 / two_pi) * va + params.KQ * params.KV / params.R_motor
    v_in = params.V_max * throttle
    c = (params.C_Q2 * rho * dia**3) * va * va + params.KQ * (params.i0 - v_in / params.R_motor)
    omega = (array_namespace(va, throttle).sqrt(b * b - 4.0 * a * c) - b) / (2.0 * a)
    j = two_pi * va / (omega * dia)
    n2 = rho * (omega / two_pi) ** 2 * dia**4
    thrust = n2 * ((params.C_T2 * j + params.C_T1) * j + params.C_T0)
    torque = n2 * dia * ((params.C_Q2 * j + params.C_Q1) * j + params.C_Q0)
    return thrust, torque
