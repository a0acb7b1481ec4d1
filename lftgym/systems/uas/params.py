"""Physical parameters of the Aerosonde small UAS (Beard & McLain, mavsim ``aerosonde_parameters``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AerosondeParams:
    """Mass, inertia, geometry, aerodynamic coefficients and propulsion of the Aerosonde (SI units).

    Every number is the one of the project's REFERENCE.md, which takes them from Beard & McLain,
    *Small Unmanned Aircraft: Theory and Practice* (2nd ed.) and its companion simulator mavsim
    (propeller and motor from McLain's addendum to chapter 4). Derived quantities (aspect ratio,
    the inertia combinations Gamma_1..Gamma_8) are properties, so a modified copy made with
    :func:`dataclasses.replace` stays consistent.

    References
    ----------
    R. W. Beard and T. W. McLain, *Small Unmanned Aircraft: Theory and Practice*, Princeton
    University Press, 2012 (2nd ed. supplement), chapters 3-4 and appendix E.
    """

    # mass and inertia
    mass: float = 11.0
    Jx: float = 0.8244
    Jy: float = 1.135
    Jz: float = 1.759
    Jxz: float = 0.1204
    # geometry, air, gravity
    S_wing: float = 0.55
    b: float = 2.8956
    c: float = 0.18994
    S_prop: float = 0.2027
    rho: float = 1.2682
    e: float = 0.9
    gravity: float = 9.81
    # longitudinal coefficients
    C_L_0: float = 0.23
    C_L_alpha: float = 5.61
    C_L_q: float = 7.95
    C_L_delta_e: float = 0.13
    C_D_0: float = 0.043
    C_D_alpha: float = 0.03
    C_D_q: float = 0.0
    C_D_delta_e: float = 0.0135
    C_D_p: float = 0.0
    C_m_0: float = 0.0135
    C_m_alpha: float = -2.74
    C_m_q: float = -38.21
    C_m_delta_e: float = -0.99
    M: float = 50.0
    alpha0: float = 0.47
    epsilon: float = 0.16
    # lateral coefficients
    C_Y_0: float = 0.0
    C_Y_beta: float = -0.98
    C_Y_p: float = 0.0
    C_Y_r: float = 0.0
    C_Y_delta_a: float = 0.075
    C_Y_delta_r: float = 0.19
    C_ell_0: float = 0.0
    C_ell_beta: float = -0.13
    C_ell_p: float = -0.51
    C_ell_r: float = 0.25
    C_ell_delta_a: float = 0.17
    C_ell_delta_r: float = 0.0024
    C_n_0: float = 0.0
    C_n_beta: float = 0.073
    C_n_p: float = 0.069
    C_n_r: float = -0.095
    C_n_delta_a: float = -0.011
    C_n_delta_r: float = -0.069
    # propeller and motor (McLain addendum)
    D_prop: float = 20.0 * 0.0254
    KV: float = (1.0 / 145.0) * 60.0 / (2.0 * np.pi)
    KQ: float = (1.0 / 145.0) * 60.0 / (2.0 * np.pi)
    R_motor: float = 0.042
    i0: float = 1.5
    V_max: float = 3.7 * 12.0
    C_Q2: float = -0.01664
    C_Q1: float = 0.004970
    C_Q0: float = 0.005230
    C_T2: float = -0.1079
    C_T1: float = -0.06044
    C_T0: float = 0.09357

    @property
    def AR(self) -> float:
        """Wing aspect ratio b^2 / S_wing."""
        return self.b**2 / self.S_wing

    @property
    def inertia_gammas(self) -> tuple[float, ...]:
        """``(Gamma, G1, ..., G8)``: the inertia combinations of the rotational dynamics."""
        Jx, Jy, Jz, Jxz = self.Jx, self.Jy, self.Jz, self.Jxz
        gam = Jx * Jz - Jxz**2
        return (gam,
                Jxz * (Jx - Jy + Jz) / gam,
                (Jz * (Jz - Jy) + Jxz**2) / gam,
                Jz / gam,
                Jxz / gam,
                (Jz - Jx) / Jy,
                Jxz / Jy,
                ((Jx - Jy) * Jx + Jxz**2) / gam,
                Jx / gam)


AEROSONDE = AerosondeParams()
