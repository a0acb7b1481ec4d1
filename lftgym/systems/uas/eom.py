"""Rigid-body equations of motion of the fixed-wing UAS, state order [omega, v, lambda, p].

Body rates ``omega = (p, q, r)``, body velocity ``v = (u, v, w)``, 3-2-1 Euler angles
``lambda = (phi, theta, psi)`` and inertial position ``(north, east, down)``; the inputs are the
body force ``F`` (aerodynamic plus propulsive, without gravity) and body moment ``M``. Gravity is
inside the EOM, so the EOM alone is nonlinear in lambda through gravity and the kinematics
(Beard & McLain, eqs. (3.14)-(3.17)).
"""

from __future__ import annotations

import numpy as np

from lftgym.backend import array_namespace, stack_last
from lftgym.errors import ShapeError
from lftgym.system import NonlinearSystem
from lftgym.systems.uas.params import AEROSONDE, AerosondeParams

STATE_NAMES = ("p", "q", "r", "u", "v", "w", "phi", "theta", "psi", "pn", "pe", "pd")
INPUT_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def eom_derivative(x, u, params: AerosondeParams = AEROSONDE) -> np.ndarray:
    """State derivative of the 6-DOF rigid body, vectorised over any leading batch shape.

    Written only with ``sin``, ``cos``, products and quotients, so complex-step differentiation
    is exact; backend-generic (numpy or JAX arrays, :func:`~lftgym.backend.array_namespace`); no input checks (this is the hot function of every simulation; validated entry
    points are :func:`eom` and :func:`lftgym.systems.uas.trim.trim`).

    Parameters
    ----------
    x : array, shape (..., 12)
        States in the order of :data:`STATE_NAMES`.
    u : array, shape (..., 6)
        Body force and moment ``[Fx, Fy, Fz, Mx, My, Mz]`` (N, N m), gravity excluded.
    params : AerosondeParams
        Mass and inertia.

    Returns
    -------
    array, shape broadcast(...) + (12,)
        ``[p', q', r', u', v', w', phi', theta', psi', north', east', down']``.

    References
    ----------
    Beard & McLain, *Small Unmanned Aircraft*, chapter 3 (eqs. (3.14)-(3.17)); the paper's
    eq. (3) with x = [omega, v, lambda, p] and u = [F, M] (Section VI).
    """
    xp = array_namespace(x, u)
    p, q, r = x[..., 0], x[..., 1], x[..., 2]
    vu, vv, vw = x[..., 3], x[..., 4], x[..., 5]
    sph, cph = xp.sin(x[..., 6]), xp.cos(x[..., 6])
    sth, cth = xp.sin(x[..., 7]), xp.cos(x[..., 7])
    sps, cps = xp.sin(x[..., 8]), xp.cos(x[..., 8])
    ell, m_y, n_z = u[..., 3], u[..., 4], u[..., 5]
    _, g1, g2, g3, g4, g5, g6, g7, g8 = params.inertia_gammas
    inv_m, grav = 1.0 / params.mass, params.gravity

    pq, qr = p * q, q * r
    dp = g1 * pq - g2 * qr + g3 * ell + g4 * n_z
    dq = g5 * p * r - g6 * (p * p - r * r) + m_y / params.Jy
    dr = g7 * pq - g1 * qr + g4 * ell + g8 * n_z

    g_cth = grav * cth
    du = r * vv - q * vw + u[..., 0] * inv_m - grav * sth
    dv = p * vw - r * vu + u[..., 1] * inv_m + g_cth * sph
    dw = q * vu - p * vv + u[..., 2] * inv_m + g_cth * cph

    # Euler-angle kinematics: q sin(phi) + r cos(phi) appears in theta-, phi- and psi-rates.
    qs_rc = q * sph + r * cph
    dphi = p + qs_rc * (sth / cth)
    dtheta = q * cph - r * sph
    dpsi = qs_rc / cth

    # Position: R(phi, theta, psi) [u, v, w]; the body velocity first rotated by phi, then theta.
    v_mid = vv * cph - vw * sph            # y-component after undoing roll
    w_mid = vv * sph + vw * cph            # z-component after undoing roll
    u_lvl = vu * cth + w_mid * sth         # x-component in the level (heading) frame
    dpn = u_lvl * cps - v_mid * sps
    dpe = u_lvl * sps + v_mid * cps
    dpd = -vu * sth + w_mid * cth
    return stack_last([dp, dq, dr, du, dv, dw, dphi, dtheta, dpsi, dpn, dpe, dpd])


def eom(params: AerosondeParams = AEROSONDE) -> NonlinearSystem:
    """The UAS equations of motion as a :class:`~lftgym.system.NonlinearSystem`.

    States ``[omega, v, lambda, p]`` (:data:`STATE_NAMES`), inputs ``[F, M]``
    (:data:`INPUT_NAMES`), output the state. ``f`` checks the last dimensions of its arguments
    (cheap; no copy) and raises :class:`~lftgym.errors.ShapeError` on a mismatch, then calls
    :func:`eom_derivative`.
    """
    if not isinstance(params, AerosondeParams):
        raise ShapeError(f"params must be an AerosondeParams, got {type(params).__name__}")

    def f(x, u):
        x, u = np.asarray(x), np.asarray(u)
        if x.ndim == 0 or x.shape[-1] != len(STATE_NAMES):
            raise ShapeError(f"the UAS state must have last dimension {len(STATE_NAMES)} "
                             f"{STATE_NAMES}, got shape {x.shape}")
        if u.ndim == 0 or u.shape[-1] != len(INPUT_NAMES):
            raise ShapeError(f"the UAS input must have last dimension {len(INPUT_NAMES)} "
                             f"{INPUT_NAMES}, got shape {u.shape}")
        return eom_derivative(x, u, params)

    return NonlinearSystem(f=f, state_names=STATE_NAMES, input_names=INPUT_NAMES, name="uas-eom")
