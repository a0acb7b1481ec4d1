"""The UAS trajectory-tracking controller: discrete H-infinity state feedback with integral action.

Design model (sample time ``dt``, deviations from the trim; the loop's order of operations, see
:mod:`lftgym.systems.uas.closed_loop`): at sample ``k`` the controller issues the actuator
command ``c(k)``; the actuators advance to ``a(k+1) = Aa a(k) + Ba c(k)``; the aerodynamic and
propulsive force and moment ``F(k) = Fx x(k) + Fa a(k+1) + Fw w(k)`` are held over the interval,
and the rigid body moves to ``x(k+1) = A_d x(k) + B_d F(k)`` (the ZOH-discretised EOM, the
paper's eq. (4)). Integrators ``xi(k+1) = xi(k) + dt e_p(k)`` accumulate the position tracking
errors ``e_p`` (along-track, cross-track, down, in the reference's path frame). The design state
is ``s = [x (12), a (4), xi (3)]``, the exogenous input the body-axis gust ``w`` (scaled by the
light-turbulence sigmas), and the performance output ``z`` weights the state errors, the
integrals and the commands (:data:`DEFAULT_WEIGHTS`). :class:`~lftgym.control.HinfStateFeedback`
gives ``c = K s``: the central controller of the game Riccati equation at a level 20 % above the
optimum, exact to rounding (no SDP solver in the loop) and certified by the bounded real lemma. The
plant has ``D11 = 0`` and ``D12' C1 = 0`` (state and command weights on separate outputs), and
``D12' D12 = 16 I`` with the default weights; the synthesis does not rely on any of it.

Implementation: the actuator positions are not measured, so the controller runs its own copy of
the (unsaturated) actuator lags, driven by its own commands. The controller is thus the discrete
LTI system with state ``[a_hat (4), xi (3)]``, input the tracking error ``e`` (12) and output the
command deviation ``c`` (4)::

    c(k)        = K_a a_hat(k) + K_i xi(k) + K_x e(k)
    a_hat(k+1)  = Aa a_hat(k) + Ba c(k)
    xi(k+1)     = xi(k) + dt T e(k)

where ``T`` picks the position errors. The command sent to the actuators is the trim control
plus ``c``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from lftgym.control.riccati import HinfStateFeedback
from lftgym.errors import ConfigError
from lftgym.linearize import jacobian, linearize
from lftgym.statespace import StateSpace, zoh
from lftgym.systems.uas.actuators import Actuators
from lftgym.systems.uas.aerodynamics import forces_moments
from lftgym.systems.uas.eom import STATE_NAMES, eom
from lftgym.systems.uas.trim import Trim, trim
from lftgym.systems.uas.wind import dryden_params

#: Performance weights: 1 / (acceptable deviation) per state error, integral and command.
DEFAULT_WEIGHTS: dict[str, float] = {
    "p": 1.0, "q": 1.0, "r": 1.0,            # 1 rad/s
    "u": 0.5, "v": 0.2, "w": 0.2,            # 2 m/s, 5 m/s
    "phi": 2.0, "theta": 2.0, "psi": 2.0,    # 0.5 rad
    "pn": 0.1, "pe": 0.2, "pd": 0.2,         # 10 m, 5 m
    "int_pn": 0.01, "int_pe": 0.02, "int_pd": 0.02,   # integrated error, m s
    "elevator": 4.0, "aileron": 4.0, "rudder": 4.0, "throttle": 4.0,
}

INTEGRATED = ("pn", "pe", "pd")
_INTEGRATED_INDEX = [STATE_NAMES.index(s) for s in INTEGRATED]


def aero_jacobians(condition: Trim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of ``[F; M]`` w.r.t. the EOM state, control positions and body wind at trim.

    Returns ``(Fx (6, 12), Fa (6, 4), Fw (6, 3))`` by complex step (exact to rounding).
    """
    def fun(z):
        force, moment = forces_moments(z[..., :12], z[..., 12:16], z[..., 16:19])
        return np.concatenate([force, moment], axis=-1)

    jac = jacobian(fun, np.concatenate([condition.x, condition.controls, np.zeros(3)]))
    return jac[:, :12], jac[:, 12:16], jac[:, 16:19]


def discrete_eom(condition: Trim, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A_d, B_d)``: the EOM linearised at trim and ZOH-discretised at ``dt`` (the paper's eq. (4))."""
    lin = linearize(eom(), condition.x, condition.u)
    return zoh(lin.A, lin.B, dt)


@dataclass(frozen=True, eq=False)
class TrackingController:
    """A designed tracking controller (see the module docstring for the equations).

    Attributes
    ----------
    system : StateSpace
        Discrete controller: state ``[a_hat (4), xi (3)]``, input ``e`` (12), output ``c`` (4).
    trim_controls : array (4,)
        Trim ``[elevator, aileron, rudder, throttle]``; the command is ``trim_controls + c``.
    gain : array (4, 19)
        State-feedback gain on ``[x (12), a (4), xi (3)]``.
    gamma : float
        H-infinity level of the design loop (gust to weighted errors): the design level
        ``(1 + gamma_margin) gamma_opt``, certified for the gain.
    gamma_opt : float
        Optimal state-feedback level of the design plant (bisection to 1e-9 relative).
    design_loop : StateSpace
        The closed design loop (for the record).
    dt : float
        Sample time (s).
    airspeed : float
        Trim airspeed of the design (m/s).
    weights : dict
        The performance weights used (:data:`DEFAULT_WEIGHTS` with overrides).
    """

    system: StateSpace
    trim_controls: np.ndarray
    gain: np.ndarray
    gamma: float
    gamma_opt: float
    design_loop: StateSpace
    dt: float
    airspeed: float
    weights: dict[str, float] = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        """Number of controller states (7)."""
        return self.system.n

    def step(self, state: np.ndarray, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sample for a batch: ``(state (batch, 7), e (batch, 12)) -> (next state, command)``.

        The command is absolute (trim controls added).
        """
        sys = self.system
        c = state @ sys.C.T + error @ sys.D.T
        return state @ sys.A.T + error @ sys.B.T, c + self.trim_controls


def design_plant(condition: Trim, actuators: Actuators, dt: float, weights: dict[str, float],
                 gust_scale: np.ndarray) -> StateSpace:
    """The weighted discrete design plant: inputs ``[w (3); c (4)]``, state ``[x; a; xi]``.

    ``w`` is the body gust divided by ``gust_scale``; outputs the weighted performance ``z``.
    """
    Ad, Bd = discrete_eom(condition, dt)
    Fx, Fa, Fw = aero_jacobians(condition)
    act = actuators.linear(dt)
    Aa, Ba = act.A, act.B
    n = 12 + 4 + 3
    A = np.zeros((n, n))
    B = np.zeros((n, 3 + 4))
    A[:12, :12] = Ad + Bd @ Fx
    A[:12, 12:16] = Bd @ Fa @ Aa
    A[12:16, 12:16] = Aa
    A[16:, 16:] = np.eye(3)
    A[16:, _INTEGRATED_INDEX] = dt * np.eye(3)
    B[:12, :3] = Bd @ Fw @ np.diag(gust_scale)
    B[:12, 3:] = Bd @ Fa @ Ba
    B[12:16, 3:] = Ba
    state_w = np.array([weights[s] for s in STATE_NAMES] + [0.0] * 4
                       + [weights[f"int_{s}"] for s in INTEGRATED])
    cmd_w = [weights[s] for s in ("elevator", "aileron", "rudder", "throttle")]
    weighted = np.flatnonzero(state_w)           # one output per weighted state, then the commands
    C = np.vstack([np.diag(state_w)[weighted], np.zeros((4, n))])
    D = np.zeros((C.shape[0], 7))
    D[-4:, 3:] = np.diag(cmd_w)
    return StateSpace(A, B, C, D, dt)


def design_controller(*, airspeed: float = 25.0, dt: float = 0.02, actuators: Actuators | None = None,
                      weights: dict[str, float] | None = None, gust_intensity: str = "light",
                      gamma_margin: float = 0.2) -> TrackingController:
    """Design the H-infinity tracking controller on the linearised, discretised aircraft at trim.

    Parameters
    ----------
    airspeed : float
        Trim airspeed (m/s), straight and level.
    dt : float
        Sample time (s).
    actuators : Actuators, optional
    weights : dict, optional
        Overrides of :data:`DEFAULT_WEIGHTS`.
    gust_intensity : str
        Dryden intensity whose sigmas scale the design disturbance.
    gamma_margin : float
        Design level relative to the optimum, passed to :class:`~lftgym.control.HinfStateFeedback`.

    Raises
    ------
    SynthesisError
        If no stabilising design exists or the design fails its certificate (the message says which).
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ConfigError(f"the sample time must be positive, got {dt!r}")
    actuators = Actuators() if actuators is None else actuators
    merged = dict(DEFAULT_WEIGHTS)
    for key, value in (weights or {}).items():
        if key not in merged:
            raise ConfigError(f"unknown weight {key!r}; known: {sorted(merged)}")
        merged[key] = float(value)
    condition = trim(airspeed)
    plant = design_plant(condition, actuators, dt, merged, dryden_params(gust_intensity).sigmas)
    synth = HinfStateFeedback(gamma_margin=gamma_margin).fit(plant, 4)
    K = synth.K_
    Kx, Ka, Ki = K[:, :12], K[:, 12:16], K[:, 16:]
    act = actuators.linear(dt)
    T = np.zeros((3, 12))
    T[np.arange(3), _INTEGRATED_INDEX] = 1.0
    A = np.block([[act.A + act.B @ Ka, act.B @ Ki], [np.zeros((3, 4)), np.eye(3)]])
    B = np.vstack([act.B @ Kx, dt * T])
    system = StateSpace(A, B, np.hstack([Ka, Ki]), Kx, dt)
    return TrackingController(system=system, trim_controls=np.array(condition.controls), gain=K,
                              gamma=synth.gamma_, gamma_opt=synth.gamma_opt_, design_loop=synth.closed_loop_, dt=float(dt),
                              airspeed=float(airspeed), weights=merged)


def default_controller(airspeed: float = 25.0, dt: float = 0.02) -> TrackingController:
    """The default design at ``(airspeed, dt)``, computed once per process (in memory only)."""
    return _cached_design(float(airspeed), float(dt))


@functools.cache
def _cached_design(airspeed: float, dt: float) -> TrackingController:
    return design_controller(airspeed=airspeed, dt=dt)
