"""Wings-level, constant flight-path-angle trim of the Aerosonde (no wind)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from lftgym._checks import as_finite_array
from lftgym.errors import ConfigError, ShapeError, TrimError
from lftgym.linearize import jacobian
from lftgym.systems.uas.actuators import Actuators
from lftgym.systems.uas.aerodynamics import CONTROL_NAMES, forces_moments
from lftgym.systems.uas.eom import STATE_NAMES, eom_derivative
from lftgym.systems.uas.params import AEROSONDE, AerosondeParams

_TOL = 1e-8
_NO_WIND = np.zeros(3)


@dataclass(frozen=True, eq=False)
class Trim:
    """A trim condition: EOM state and input, aerodynamic angles and control positions.

    Attributes
    ----------
    x : array (12,)
        EOM state (rates zero, ``phi = psi = 0``, position zero).
    u : array (6,)
        Trim force and moment ``[Fx, Fy, Fz, Mx, My, Mz]`` (gravity excluded).
    alpha, beta : float
        Angle of attack and sideslip (rad).
    elevator, aileron, rudder, throttle : float
        Control positions (rad, throttle in [0, 1]).
    controls : array (4,)
        ``[elevator, aileron, rudder, throttle]``.
    airspeed, flight_path_angle : float
        The requested condition (m/s, rad).
    residual : float
        Max abs of the EOM derivative over the states except the positions.
    """

    x: np.ndarray
    u: np.ndarray
    alpha: float
    beta: float
    elevator: float
    aileron: float
    rudder: float
    throttle: float
    controls: np.ndarray
    airspeed: float
    flight_path_angle: float
    residual: float


def _trim_state(z, airspeed: float, gamma: float) -> np.ndarray:
    """EOM state for unknowns ``z = [alpha, beta, elevator, aileron, rudder, throttle]`` (batched)."""
    alpha, beta = z[..., 0], z[..., 1]
    cb = np.cos(beta)
    zero = np.zeros_like(alpha)
    # Wings level: the climb rate is Va sin(gamma) = Va cos(beta) sin(theta - alpha).
    theta = alpha + np.arcsin(np.sin(gamma) / cb)
    return np.stack([zero, zero, zero, airspeed * np.cos(alpha) * cb, airspeed * np.sin(beta),
                     airspeed * np.sin(alpha) * cb, zero, theta, zero, zero, zero, zero], axis=-1)


def _residual(z, airspeed: float, gamma: float, params: AerosondeParams) -> np.ndarray:
    """Rate and velocity derivatives at the trim unknowns ``z`` (batched, complex-step safe)."""
    x = _trim_state(z, airspeed, gamma)
    force, moment = forces_moments(x, z[..., 2:], _NO_WIND, params)
    return eom_derivative(x, np.concatenate([force, moment], axis=-1), params)[..., :6]


def _initial_guess(airspeed: float, gamma: float, params: AerosondeParams) -> np.ndarray:
    """Linear-aerodynamics guess: lift balances weight, pitching moment zero."""
    qbar_s = 0.5 * params.rho * airspeed**2 * params.S_wing
    c_lift = params.mass * params.gravity * np.cos(gamma) / qbar_s
    alpha = float(np.clip((c_lift - params.C_L_0) / params.C_L_alpha, -0.2, 0.4))
    elevator = -(params.C_m_0 + params.C_m_alpha * alpha) / params.C_m_delta_e
    return np.array([alpha, 0.0, elevator, 0.0, 0.0, 0.6])


def _condition(airspeed: float, gamma: float) -> str:
    return f"airspeed {airspeed:g} m/s, flight-path angle {np.degrees(gamma):g} deg"


def trim(airspeed: float = 25.0, flight_path_angle: float = 0.0, params: AerosondeParams = AEROSONDE,
         *, actuators: Actuators | None = None) -> Trim:
    """Wings-level trim at a given airspeed and constant flight-path angle, without wind.

    Solves the six force and moment balances (derivatives of ``omega`` and ``v`` zero) for
    ``[alpha, beta, elevator, aileron, rudder, throttle]`` with ``phi = psi = 0``, zero body rates
    and ``theta`` set by the flight-path angle: a Levenberg-Marquardt least-squares solve from a
    linear-aerodynamics guess, polished by Newton steps with a complex-step Jacobian.

    Parameters
    ----------
    airspeed : float
        Airspeed Va (m/s), positive.
    flight_path_angle : float
        Flight-path angle gamma (rad), positive climbing.
    params : AerosondeParams
    actuators : Actuators, optional
        Limits the trim controls must respect (default :class:`Actuators()`).

    Returns
    -------
    Trim

    Raises
    ------
    ShapeError
        If the airspeed or flight-path angle is not a scalar, or is NaN or inf.
    ConfigError
        If the airspeed or flight-path angle is not a number, or out of range.
    TrimError
        If no trim exists for the condition: the balances have no root (e.g. lift short of
        weight), the angle of attack is beyond stall, or a control is outside its limits.
    """
    actuators = Actuators() if actuators is None else actuators
    try:
        va = float(as_finite_array(airspeed, "airspeed", ndim=0))
        gamma = float(as_finite_array(flight_path_angle, "flight_path_angle", ndim=0))
    except ShapeError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"airspeed and flight_path_angle must be numbers, got {airspeed!r}, "
                          f"{flight_path_angle!r}") from exc
    if not va > 0:
        raise ConfigError(f"the airspeed must be positive (m/s), got {airspeed!r}")
    if not abs(gamma) < np.pi / 2:
        raise ConfigError("the flight-path angle must be within +-90 deg (in rad), "
                          f"got {flight_path_angle!r}")
    if not isinstance(params, AerosondeParams):
        raise ConfigError(f"params must be an AerosondeParams, got {type(params).__name__}")
    where = _condition(va, gamma)

    def fun(z):
        return _residual(z, va, gamma, params)

    with np.errstate(all="ignore"):
        bound = np.array([0.8, 0.5, np.pi / 2, np.pi / 2, np.pi / 2, 5.0])
        solution = least_squares(fun, _initial_guess(va, gamma, params), method="trf",
                                 bounds=(-bound, bound), x_scale=np.array([0.1, 0.1, 0.1, 0.1, 0.1, 0.3]),
                                 xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
        z = solution.x
        res = fun(z)
        if np.all(np.isfinite(res)) and np.max(np.abs(res)) < 1e-5:
            for _ in range(8):
                if np.max(np.abs(res)) < 1e-12:
                    break
                try:
                    z = z - np.linalg.solve(jacobian(fun, z), res)
                except np.linalg.LinAlgError:
                    break
                res = fun(z)
    residual = float(np.max(np.abs(res))) if np.all(np.isfinite(res)) else np.inf
    alpha, beta = float(z[0]), float(z[1])
    if residual > _TOL:
        stalled = (f"; the solver pushed alpha to {np.degrees(alpha):.1f} deg, beyond the stall "
                   f"angle {np.degrees(params.alpha0):.1f} deg: the wing cannot lift the weight, "
                   "fly faster") if alpha > params.alpha0 else ""
        raise TrimError(f"no trim found at {where}: the force and moment balances leave a residual "
                        f"of {residual:.3g}{stalled or ' (lift, thrust or control power is not enough)'}; "
                        "choose another airspeed or flight-path angle")
    if alpha > params.alpha0:
        raise TrimError(f"no trim below stall at {where}: the balance needs alpha = "
                        f"{np.degrees(alpha):.1f} deg beyond the stall angle "
                        f"{np.degrees(params.alpha0):.1f} deg; fly faster")
    controls = z[2:].copy()
    for i, name in enumerate(CONTROL_NAMES):
        if not actuators.lower[i] <= controls[i] <= actuators.upper[i]:
            raise TrimError(f"no trim within the actuator limits at {where}: {name} would be "
                            f"{controls[i]:.4g}, outside [{actuators.lower[i]:.4g}, "
                            f"{actuators.upper[i]:.4g}]; choose another airspeed or flight-path angle")
    x = _trim_state(z, va, gamma)
    force, moment = forces_moments(x, controls, _NO_WIND, params)
    u = np.concatenate([force, moment])
    full = eom_derivative(x, u, params)[:9]
    x.setflags(write=False)
    u.setflags(write=False)
    controls.setflags(write=False)
    return Trim(x=x, u=u, alpha=alpha, beta=beta, elevator=float(controls[0]),
                aileron=float(controls[1]), rudder=float(controls[2]), throttle=float(controls[3]),
                controls=controls, airspeed=va, flight_path_angle=gamma,
                residual=float(np.max(np.abs(full))))


def format_trim(condition: Trim) -> str:
    """A readable table of a trim condition (angles in degrees)."""
    deg = np.degrees
    lines = [f"Aerosonde trim: airspeed {condition.airspeed:g} m/s, flight-path angle "
             f"{deg(condition.flight_path_angle):g} deg (residual {condition.residual:.2e})",
             f"  alpha    {deg(condition.alpha):10.5f} deg     beta     {deg(condition.beta):10.5f} deg",
             f"  elevator {deg(condition.elevator):10.5f} deg     aileron  {deg(condition.aileron):10.5f} deg",
             f"  rudder   {deg(condition.rudder):10.5f} deg     throttle {condition.throttle:10.5f}",
             "  state  " + "  ".join(f"{n}={v:.6g}" for n, v in zip(STATE_NAMES, condition.x)),
             "  input  " + "  ".join(f"{n}={v:.6g}" for n, v in
                                     zip(("Fx", "Fy", "Fz", "Mx", "My", "Mz"), condition.u))]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m lftgym.systems.uas.trim [--airspeed 25] [--gamma-deg 0]``.

    Returns the exit status: 0, or 2 with one ``error:`` line when no trim exists there.
    """
    from lftgym._cli import run_command
    parser = argparse.ArgumentParser(description="Print the wings-level trim of the Aerosonde UAS.")
    parser.add_argument("--airspeed", type=float, default=25.0, help="airspeed in m/s (default 25)")
    parser.add_argument("--gamma-deg", type=float, default=0.0,
                        help="flight-path angle in degrees (default 0)")
    args = parser.parse_args(argv)
    return run_command(lambda: print(format_trim(trim(args.airspeed, np.radians(args.gamma_deg)))),
                       interrupted="nothing was saved")


if __name__ == "__main__":
    raise SystemExit(main())
