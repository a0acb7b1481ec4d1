"""Aerosonde aerodynamic and propulsive forces and moments in body axes.

Inputs are the 12 EOM states (:data:`lftgym.systems.uas.eom.STATE_NAMES`), the control surface
and throttle positions ``[elevator, aileron, rudder, throttle]`` (rad, rad, rad, [0, 1]) and the
wind velocity in body axes. The result feeds :func:`lftgym.systems.uas.eom.eom_derivative`
as its input ``[F, M]`` (gravity is inside the EOM, not here).
"""

from __future__ import annotations

import numpy as np

from lftgym.backend import array_namespace
from lftgym.systems.uas.params import AEROSONDE, AerosondeParams
from lftgym.systems.uas.propulsion import propeller

CONTROL_NAMES = ("elevator", "aileron", "rudder", "throttle")


def wind_to_body(x, wind_ned) -> np.ndarray:
    """Rotate an inertial (north, east, down) wind velocity into body axes: ``R(lambda)^T w``.

    Parameters
    ----------
    x : array, shape (..., 12)
        EOM states (only the Euler angles, entries 6-8, are used).
    wind_ned : array, shape (..., 3)
        Wind velocity in the inertial frame (m/s).

    Returns
    -------
    array, shape broadcast(...) + (3,)
    """
    xp = array_namespace(x, wind_ned)
    sph, cph = xp.sin(x[..., 6]), xp.cos(x[..., 6])
    sth, cth = xp.sin(x[..., 7]), xp.cos(x[..., 7])
    sps, cps = xp.sin(x[..., 8]), xp.cos(x[..., 8])
    wn, we, wd = wind_ned[..., 0], wind_ned[..., 1], wind_ned[..., 2]
    # Undo heading, then pitch, then roll.
    w_x1 = wn * cps + we * sps
    w_y1 = -wn * sps + we * cps
    w_xb = w_x1 * cth - wd * sth
    w_z2 = w_x1 * sth + wd * cth
    return xp.stack([w_xb, w_y1 * cph + w_z2 * sph, -w_y1 * sph + w_z2 * cph], axis=-1)


def air_data(x, wind_body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Airspeed, angle of attack and sideslip from the body velocity relative to the air.

    ``(u_r, v_r, w_r) = v - wind_body``; ``Va = sqrt(u_r^2 + v_r^2 + w_r^2)``,
    ``alpha = arctan(w_r / u_r)`` (equal to ``atan2`` for ``u_r > 0``, and complex-step safe),
    ``beta = arcsin(v_r / Va)``.

    Parameters
    ----------
    x : array, shape (..., 12)
        EOM states (entries 3-5 are the body velocity).
    wind_body : array, shape (..., 3)
        Wind velocity in body axes (steady wind rotated to body plus gusts).

    Returns
    -------
    Va, alpha, beta : arrays of the broadcast batch shape.
    """
    xp = array_namespace(x, wind_body)
    ur = x[..., 3] - wind_body[..., 0]
    vr = x[..., 4] - wind_body[..., 1]
    wr = x[..., 5] - wind_body[..., 2]
    va = xp.sqrt(ur * ur + vr * vr + wr * wr)
    return va, xp.arctan(wr / ur), xp.arcsin(vr / va)


def lift_drag_coefficients(alpha, params: AerosondeParams = AEROSONDE) -> tuple[np.ndarray, np.ndarray]:
    """Nonlinear lift and drag coefficients ``C_L(alpha)``, ``C_D(alpha)`` (Beard & McLain, ch. 4).

    The lift blends the linear model into a flat plate, ``2 sign(alpha) sin^2(alpha) cos(alpha)``,
    through ``sigma(alpha)`` (transition rate ``M``, cut-off ``alpha0``); the drag is
    ``C_D_p + (C_L_0 + C_L_alpha alpha)^2 / (pi e AR)``. ``sign`` is taken of the real part, so the
    functions are complex-step safe.
    """
    xp = array_namespace(alpha)
    e_minus = xp.exp(-params.M * (alpha - params.alpha0))
    e_plus = xp.exp(params.M * (alpha + params.alpha0))
    sigma = (1.0 + e_minus + e_plus) / ((1.0 + e_minus) * (1.0 + e_plus))
    cl_lin = params.C_L_0 + params.C_L_alpha * alpha
    sa = xp.sin(alpha)
    plate = 2.0 * xp.sign(xp.real(alpha)) * sa * sa * xp.cos(alpha)
    c_lift = cl_lin + sigma * (plate - cl_lin)
    c_drag = params.C_D_p + cl_lin * cl_lin / (np.pi * params.e * params.AR)
    return c_lift, c_drag


def forces_moments(x, controls, wind_body, params: AerosondeParams = AEROSONDE
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Body force (aerodynamic + thrust, no gravity) and moment (aerodynamic + propeller torque).

    Vectorised over any leading batch shape (the arguments broadcast); complex-step safe for
    ``u_r > 0``; no input checks (a hot function of the closed-loop simulation).

    Parameters
    ----------
    x : array, shape (..., 12)
        EOM states.
    controls : array, shape (..., 4)
        ``[elevator, aileron, rudder, throttle]`` positions (rad, rad, rad, throttle in [0, 1]).
    wind_body : array, shape (..., 3)
        Wind velocity in body axes (m/s).
    params : AerosondeParams

    Returns
    -------
    F, M : arrays, shape broadcast(...) + (3,)
        ``F = [Fx, Fy, Fz]`` (N) and ``M = [l, m, n]`` (N m); the roll moment includes the
        propeller reaction ``-Q``.

    References
    ----------
    Beard & McLain, *Small Unmanned Aircraft*, chapter 4 (the summary of forces and moments),
    with the nonlinear lift and drag of :func:`lift_drag_coefficients` and McLain's propeller model
    (:func:`~lftgym.systems.uas.propulsion.propeller`), as in mavsim's ``forces_moments``; the
    paper's Section VI uses these as the input u = [F, M] of the EOM.
    """
    xp = array_namespace(x, controls, wind_body)
    va, alpha, beta = air_data(x, wind_body)
    p, q, r = x[..., 0], x[..., 1], x[..., 2]
    d_e, d_a, d_r = controls[..., 0], controls[..., 1], controls[..., 2]
    c_lift, c_drag = lift_drag_coefficients(alpha, params)

    qbar_s = (0.5 * params.rho * params.S_wing) * va * va
    half_c_va = (0.5 * params.c) / va
    half_b_va = (0.5 * params.b) / va
    qc = q * half_c_va
    pb, rb = p * half_b_va, r * half_b_va

    lift = qbar_s * (c_lift + params.C_L_q * qc + params.C_L_delta_e * d_e)
    drag = qbar_s * (c_drag + params.C_D_q * qc + params.C_D_delta_e * d_e)
    ca, sa = xp.cos(alpha), xp.sin(alpha)
    thrust, torque = propeller(va, controls[..., 3], params)

    fx = sa * lift - ca * drag + thrust
    fz = -(ca * lift + sa * drag)
    fy = qbar_s * (params.C_Y_0 + params.C_Y_beta * beta + params.C_Y_p * pb + params.C_Y_r * rb
                   + params.C_Y_delta_a * d_a + params.C_Y_delta_r * d_r)
    qbar_sb = qbar_s * params.b
    mx = qbar_sb * (params.C_ell_0 + params.C_ell_beta * beta + params.C_ell_p * pb
                    + params.C_ell_r * rb + params.C_ell_delta_a * d_a
                    + params.C_ell_delta_r * d_r) - torque
    my = (qbar_s * params.c) * (params.C_m_0 + params.C_m_alpha * alpha + params.C_m_q * qc
                                + params.C_m_delta_e * d_e)
    mz = qbar_sb * (params.C_n_0 + params.C_n_beta * beta + params.C_n_p * pb + params.C_n_r * rb
                    + params.C_n_delta_a * d_a + params.C_n_delta_r * d_r)
    return xp.stack([fx, fy, fz], axis=-1), xp.stack([mx, my, mz], axis=-1)
