"""The batched closed loop of the fixed-wing UAS (the paper's Fig. 3), sampled at ``dt``.

At each sample ``k``, for the whole batch at once:

1. the sensors measure the full EOM state with additive noise, ``y = x + n_s``;
2. the tracking controller (:mod:`~lftgym.systems.uas.controller`) turns the tracking error
   ``e = T_ref(y - x_ref)`` (position error rotated into the reference path frame, heading error
   wrapped to ``[-pi, pi)``) into actuator commands;
3. the actuators advance over ``dt`` (first-order lags with rate and position limits);
4. the wind in body axes is the steady NED wind rotated into body axes plus the Dryden gust
   ``C eta(k)``; the aerodynamic and propulsive ``F, M`` follow from the state, the new actuator
   positions and that wind; ``u_bar = [F; M] - u_trim`` is held over the interval;
5. the EOM advances over ``dt`` with ``u_bar`` held (RK4, :data:`RK4_SUBSTEPS` substeps; the
   zero-order-hold sampling of the paper's eqs. (4) and (6)); the Dryden state advances,
   ``eta(k+1) = A_w eta(k) + B_w n_t(k)``.

Deviation coordinates: ``x_bar = x - x_trim(t)``, where the trim position moves along the
straight-and-level trim path, ``x_trim(t) = x_trim + t f(x_trim, u_trim)``. Positions do not enter
``f``, so ``x_bar(k+1) = x_bar(k) + ...`` is time invariant and its linearisation is exactly
``A_d x_bar + B_d u_bar`` of the paper's eq. (4).

Disturbance ``d(k)`` (``n_disturbance = 18`` channels, names in :attr:`ClosedLoop.disturbance_names`),
normalised: each channel in units of its physical intensity, so that gamma and every falsified
``||y|| / ||d||`` are in these units (the IQC's linear loop, :meth:`ClosedLoop.linear_interconnection`,
uses the same definition):

=================  ============================================  ====================================
channels           unit of d                                     physical scale (what d = 1 means)
=================  ============================================  ====================================
``wind_n/e/d``     m/s (NED wind, may vary from sample to        1 m/s of wind
                   sample; "steady" when held)
``turb_u/v/w``     per unit continuous-time white-noise          the Dryden filters ``H(s)`` of
                   intensity: ``d`` is the input of the          :mod:`~lftgym.systems.uas.wind`
                   Dryden filters ``H(s)`` (held over each       reach their sigmas (light, moderate)
                   sample)                                       for white ``d`` of intensity pi,
                                                                 i.e. samples ``sqrt(pi / dt) N(0, 1)``
``noise_<state>``  per unit sigma of that sensor (the sigma      ``sigma_i``: gyro on the rates,
                   multiplies inside the loop)                   airspeed-from-differential-pressure
                                                                 on the body velocities, 0.0025 rad
                                                                 (the accelerometer's 0.0025 g) on
                                                                 the attitude, GPS on the position
=================  ============================================  ====================================

:func:`physical_disturbance` draws the physical turbulence and sensor noise in these units; a
discrete signal ``d`` held over each sample of a continuous-time channel has ``||d||_l2 sqrt(dt)``
as its L2 norm, so the turbulence channels' gains approach those of the continuous filters.
Three driving channels as in the paper (whose d had 3 + 3 + 7 channels); stationary gust variances
within 1 % of ``sigma^2`` at ``dt = 0.02``.

Two backends, one model: steps 1-5 (:meth:`ClosedLoop.step`, with the divergence rule in
:meth:`ClosedLoop.sample`) and the physics they call are written against the array namespace of
their arguments (:mod:`lftgym.backend`), so :meth:`ClosedLoop.advance` runs them either as the
batched numpy loop (the reference, complex-step safe) or compiled, as one jitted loop
(:class:`~lftgym.backend.Scan`, the default where JAX is installed); ``tests/test_compiled.py``
holds the two to each other.
The reference histories, noise and disturbance scaling are computed in numpy on both paths.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.backend import Scan, array_namespace, set_last
from lftgym.errors import ConfigError, ShapeError
from lftgym.integrate import rk4_step
from lftgym.linearize import jacobian
from lftgym.statespace import StateSpace, zoh
from lftgym.systems.uas import reference as ref
from lftgym.systems.uas.actuators import Actuators
from lftgym.systems.uas.aerodynamics import forces_moments, wind_to_body
from lftgym.systems.uas.controller import (TrackingController, aero_jacobians, default_controller,
                                           discrete_eom)
from lftgym.systems.uas.eom import STATE_NAMES, eom_derivative
from lftgym.systems.uas.sensors import SensorNoise
from lftgym.systems.uas.trim import trim
from lftgym.systems.uas.wind import DrydenParams, dryden_filter, dryden_params

RK4_SUBSTEPS = 1
MEASUREMENT_NAMES = STATE_NAMES
#: |x_bar| beyond which a trajectory counts as diverged (rates rad/s, velocities m/s, angles rad).
DIVERGENCE_LIMITS = np.array([10.0, 10.0, 10.0, 40.0, 40.0, 40.0, 3.0, 1.4, 1e3, 1e7, 1e7, 1e7])
EomStep = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LoopState:
    """State of a batch of closed loops between segments.

    Attributes
    ----------
    x_bar : (batch, 12) EOM state deviation from the moving trim.
    actuators : (batch, 4) actuator positions (absolute).
    controller : (batch, 7) controller state.
    dryden : (batch, 5) Dryden filter state (1 + 2 + 2 for u, v, w).
    reference : ReferenceState
    step : int, the sample index k of the next sample.
    diverged : (batch,) bool, trajectories frozen after diverging.
    """

    x_bar: np.ndarray
    actuators: np.ndarray
    controller: np.ndarray
    dryden: np.ndarray
    reference: ref.ReferenceState
    step: int
    diverged: np.ndarray

    @property
    def batch(self) -> int:
        """Number of loops."""
        return self.x_bar.shape[0]


@dataclass(frozen=True)
class Segment:
    """Sampled histories over one segment, arrays (batch, steps, ...).

    ``x_bar(k)`` and ``u_bar(k)`` pair as in eq. (4): ``u_bar(k)`` is held over ``[k, k+1)``;
    ``tracking_error`` is the noise-free error ``T_ref(x - x_ref)`` (12, path-frame positions);
    ``d`` the disturbance applied; ``actuators`` the positions applied over ``[k, k+1)``
    (absolute); ``reference`` the reference histories; ``diverged`` (batch,); ``alive``
    (batch, steps): the samples before the trajectory diverged (after it, its state is frozen);
    ``states`` (batch, steps, 28): the whole loop state ``[x_bar, actuators, controller, dryden]``
    before each sample (what an adjoint linearises at; ``x_bar`` is its first 12 columns).
    """

    x_bar: np.ndarray
    u_bar: np.ndarray
    tracking_error: np.ndarray
    d: np.ndarray
    actuators: np.ndarray
    reference: ref.ReferenceSegment
    diverged: np.ndarray
    alive: np.ndarray
    states: np.ndarray


@dataclass(frozen=True)
class Flight(Segment):
    """A whole batch of flights: the :class:`Segment` of all its steps, ``time`` (steps,), the final state."""

    time: np.ndarray
    final: LoopState


def _arrays(tree) -> list[np.ndarray]:
    """The numpy arrays in a tuple tree of arrays and dataclasses of arrays."""
    if isinstance(tree, np.ndarray):
        return [tree]
    if isinstance(tree, tuple):
        return [a for t in tree for a in _arrays(t)]
    return [a for f in fields(tree) for a in _arrays(getattr(tree, f.name))]


def _wrap_angle(angle):
    """``angle`` wrapped to ``[-pi, pi)`` (complex-step safe: the real part is wrapped, the
    imaginary part, a derivative, passes unchanged)."""
    if np.iscomplexobj(angle):
        return _wrap_angle(angle.real) + 1j * angle.imag
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def measurement_sigmas(airspeed: float, sensors: SensorNoise | None = None) -> np.ndarray:
    """Noise sigma of each measured state, in the order of :data:`MEASUREMENT_NAMES`."""
    sensors = SensorNoise() if sensors is None else sensors
    rates = sensors.std(("p", "q", "r"))
    speed = sensors.std(("Va",), airspeed)
    gps = sensors.std(("pn", "pe", "pd"))
    attitude = sensors.accel / 9.81
    return np.concatenate([rates, np.repeat(speed, 3), np.full(3, attitude), gps])


def linear_eom_step(airspeed: float = 25.0, dt: float = 0.02) -> EomStep:
    """The discrete linearised EOM ``x_bar -> A_d x_bar + B_d u_bar`` (eq. (4)) as an ``eom_step``."""
    Ad, Bd = discrete_eom(trim(airspeed), dt)
    return lambda x_bar, u_bar: x_bar @ Ad.T + u_bar @ Bd.T


def physical_disturbance(rng: np.random.Generator, shape: tuple[int, ...], dt: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The physical turbulence and sensor noise in the normalised units of ``d`` (module docstring).

    Returns ``(turbulence, sensor)`` of shapes ``shape + (3,)`` and ``shape + (12,)``: the white
    Dryden driving noise of intensity pi that gives the filters' sigmas (samples
    ``sqrt(pi / dt) N(0, 1)``) and sensor noise of unit sigma (``N(0, 1)``).
    """
    turbulence = np.sqrt(np.pi / dt) * rng.standard_normal(tuple(shape) + (3,))
    return turbulence, rng.standard_normal(tuple(shape) + (len(MEASUREMENT_NAMES),))


def _turbulence(intensity, airspeed: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if intensity is None or intensity == "none":
        intensity = DrydenParams(L_u=200.0, L_v=200.0, L_w=50.0, sigma_u=0.0, sigma_v=0.0, sigma_w=0.0)
    cont = dryden_filter(airspeed, dryden_params(intensity))
    Ad, Bd = zoh(cont.A, cont.B, dt)
    return Ad, Bd, cont.C


class ClosedLoop:
    """The batched closed loop: controller, actuators, aerodynamics, propulsion, wind, sensors, EOM.

    Parameters
    ----------
    airspeed : float
        Trim airspeed (m/s); the loop is built around the straight-and-level trim.
    dt : float
        Sample time (s).
    turbulence : {"light", "moderate", "none"} or DrydenParams
        Dryden intensity (filters evaluated at the trim airspeed).
    controller : TrackingController, optional
        Default: :func:`~lftgym.systems.uas.controller.default_controller` (cached).
    eom_step : callable, optional
        ``eom_step(x_bar, u_bar) -> x_bar_next`` in deviation coordinates, batched (e.g. the
        discrete linear model of :func:`linear_eom_step` or an LPV model). Default: the nonlinear
        EOM integrated over ``dt`` by RK4.
    linear_subsystems : bool
        Replace aerodynamics/propulsion, wind rotation and actuators (unsaturated) by their
        linearisations at trim (the Dryden filters, sensors and controller are linear already).
    actuators : Actuators, optional
    sensors : SensorNoise, optional
    compiled : bool
        Run :meth:`advance` compiled (JAX) where available (the default), or as the numpy
        reference loop; both run :meth:`sample`, and the tests hold them to each other.

    Attributes
    ----------
    dt, trim, state_names, disturbance_names, n_disturbance, n_meas, measurement_sigmas
    """

    def __init__(self, *, airspeed: float = 25.0, dt: float = 0.02, turbulence="light",
                 controller: TrackingController | None = None, eom_step: EomStep | None = None,
                 linear_subsystems: bool = False, actuators: Actuators | None = None,
                 sensors: SensorNoise | None = None, compiled: bool = True) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigError(f"the sample time dt must be positive (s), got {dt!r}")
        self.dt = float(dt)
        self.trim = trim(airspeed)
        self.controller = default_controller(float(airspeed), self.dt) if controller is None else controller
        if abs(self.controller.dt - self.dt) > 1e-12:
            raise ConfigError(f"the controller was designed for dt={self.controller.dt}, the loop runs "
                              f"at dt={self.dt}; design it at the loop's sample time")
        if abs(self.controller.airspeed - self.trim.airspeed) > 1e-9:
            raise ConfigError(f"the controller was designed at {self.controller.airspeed} m/s, the loop "
                              f"trims at {self.trim.airspeed} m/s; design it at the loop's airspeed")
        self.actuators = Actuators() if actuators is None else actuators
        self.linear_subsystems = bool(linear_subsystems)
        self.state_names = tuple(f"{s}_bar" for s in STATE_NAMES)
        self.measurement_sigmas = measurement_sigmas(self.trim.airspeed, sensors)
        self.n_meas = len(MEASUREMENT_NAMES)
        self.disturbance_names = (("wind_n", "wind_e", "wind_d", "turb_u", "turb_v", "turb_w")
                                  + tuple(f"noise_{s}" for s in MEASUREMENT_NAMES))
        self.n_disturbance = len(self.disturbance_names)
        self._Aw, self._Bw, self._Cw = _turbulence(turbulence, self.trim.airspeed, self.dt)
        self._f_trim = eom_derivative(self.trim.x, self.trim.u)
        self._x_next_trim = self.trim.x + self.dt * self._f_trim
        self._eom_step = self._nonlinear_eom_step if eom_step is None else eom_step
        self._Fx, self._Fa, self._Fw = aero_jacobians(self.trim)
        self._Wrot = jacobian(lambda w: wind_to_body(self.trim.x, w), np.zeros(3))
        act = self.actuators.linear(self.dt)
        self._Aa, self._Ba = act.A, act.B
        #: one-row references of scenarios alike in every row (:meth:`_reference`)
        self._alike_references: dict[tuple, tuple] = {}
        #: the time loop over :meth:`sample`: compiled where JAX is available and the models trace
        self._scan = Scan(self.sample, name="the UAS closed loop", compiled=compiled)

    # ----------------------------------------------------------------- building blocks
    def _nonlinear_eom_step(self, x_bar: np.ndarray, u_bar: np.ndarray) -> np.ndarray:
        x = rk4_step(eom_derivative, x_bar + self.trim.x, u_bar + self.trim.u, self.dt, RK4_SUBSTEPS)
        return x - self._x_next_trim

    def _forces(self, x_bar, positions, wind_ned, gust) -> np.ndarray:
        """``u_bar``: force and moment deviation from trim (nonlinear or linearised)."""
        if self.linear_subsystems:
            wind_body = wind_ned @ self._Wrot.T + gust
            return (x_bar @ self._Fx.T + (positions - self.trim.controls) @ self._Fa.T
                    + wind_body @ self._Fw.T)
        x = x_bar + self.trim.x
        force, moment = forces_moments(x, positions, wind_to_body(x, wind_ned) + gust)
        return array_namespace(force).concatenate([force, moment], axis=-1) - self.trim.u

    def _actuate(self, positions, command) -> np.ndarray:
        if self.linear_subsystems:
            return positions @ self._Aa.T + command @ self._Ba.T
        return self.actuators.step(positions, command, self.dt)

    @staticmethod
    def _to_path_frame(e, cos_h, sin_h, *, wrap: bool = True):
        """Rotate the north/east entries (9, 10) of errors into the path frame (in place on a numpy
        array, :func:`~lftgym.backend.set_last`); wrap psi (8)."""
        if wrap:
            e = set_last(e, 8, _wrap_angle(e[..., 8]))
        dn, de = e[..., 9].copy(), e[..., 10]
        e = set_last(e, 9, cos_h * dn + sin_h * de)
        return set_last(e, 10, -sin_h * dn + cos_h * de)

    # ----------------------------------------------------------------- public API
    def trim_state(self, time) -> np.ndarray:
        """The moving trim ``x_trim(t) = x_trim + t f(x_trim, u_trim)`` at times ``t``, shape (..., 12)."""
        return self.trim.x + np.asarray(time, dtype=float)[..., None] * self._f_trim

    def initial_state(self, batch: int, x0_bar=None) -> LoopState:
        """Loops at trim (actuators at the trim controls, controller and Dryden states zero).

        Parameters
        ----------
        batch : int
        x0_bar : array (batch, 12) or (12,), optional
            Initial EOM state deviation (default zero).
        """
        if int(batch) < 1:
            raise ShapeError(f"the batch size must be at least 1, got {batch}")
        batch = int(batch)
        x0 = np.zeros((batch, 12))
        if x0_bar is not None:
            given = as_finite_array(x0_bar, "x0_bar", last_dim=12)
            if given.shape not in ((12,), (batch, 12)):
                raise ShapeError(f"x0_bar must have shape (12,) or ({batch}, 12), got {given.shape}")
            x0[:] = given
        return LoopState(x_bar=x0, actuators=np.tile(self.trim.controls, (batch, 1)),
                         controller=np.zeros((batch, self.controller.n_states)),
                         dryden=np.zeros((batch, self._Aw.shape[0])),
                         reference=ref.initial_reference(self.trim, batch), step=0,
                         diverged=np.zeros(batch, dtype=bool))

    def _segment_values(self, values, name: str, batch: int, steps: int) -> np.ndarray:
        v = as_finite_array(values, name)
        if v.ndim == 0:
            return np.full((batch, steps), float(v))
        if v.ndim == 1:
            if v.shape[0] != batch:
                raise ShapeError(f"{name} of shape {v.shape} must have one value per trajectory ({batch})")
            return np.repeat(v[:, None], steps, axis=1)
        if v.ndim != 2 or v.shape[0] != batch:
            raise ShapeError(f"{name} must be a scalar, (batch,), (batch, steps) or (batch, n_points) "
                             f"with batch={batch}, got shape {v.shape}")
        if v.shape[1] == steps:
            return v
        return ref.control_point_values(v, np.arange(steps) * self.dt, steps * self.dt)

    def _reference(self, reference: ref.ReferenceState, start: int, fpa, heading, batch: int, steps: int):
        """The reference over a segment: ``(ReferenceState, ReferenceSegment, ref_bar, cos_h, sin_h)``
        with ``ref_bar`` the reference relative to the moving trim.

        A scenario alike in every row (scalar ``fpa`` and ``heading`` and one reference state,
        e.g. the UAS pairs' straight-and-level flight) is computed for one row, kept (the pairs
        repeat it every run) and shared by the rows as read-only views.
        """
        alike = np.ndim(fpa) == 0 and np.ndim(heading) == 0 and all(
            np.all(a == a[:1]) for a in (reference.position, reference.fpa, reference.heading, reference.started))
        if not alike:
            fpa = self._segment_values(fpa, "fpa", batch, steps)
            heading = self._segment_values(heading, "heading", batch, steps)
            ref_state, ref_seg = ref.advance(self.trim, reference, fpa, heading, self.dt)
            ref_bar = ref_seg.state - self.trim_state((start + np.arange(steps)) * self.dt)
            return ref_state, ref_seg, ref_bar, np.cos(heading), np.sin(heading)
        key = (float(as_finite_array(fpa, "fpa")), float(as_finite_array(heading, "heading")), int(start),
               steps, *reference.position[0].tolist(), float(reference.fpa[0]), float(reference.heading[0]),
               bool(reference.started[0]))
        if key not in self._alike_references:
            if len(self._alike_references) >= 256:
                self._alike_references.clear()
            one = ref.ReferenceState(*(np.array(a[:1]) for a in (reference.position, reference.fpa,
                                                                  reference.heading, reference.started)))
            parts = self._reference(one, start, np.full((1, steps), key[0]), np.full((1, steps), key[1]), 1, steps)
            for a in _arrays(parts):
                a.setflags(write=False)
            self._alike_references[key] = parts
        ref_state, ref_seg, ref_bar, cos_h, sin_h = self._alike_references[key]
        rows = lambda a: np.broadcast_to(a, (batch,) + a.shape[1:])  # noqa: E731
        return (ref.ReferenceState(*(np.repeat(a, batch, axis=0) for a in (ref_state.position, ref_state.fpa,
                                                                          ref_state.heading, ref_state.started))),
                ref.ReferenceSegment(*(rows(getattr(ref_seg, f.name)) for f in fields(ref.ReferenceSegment))),
                rows(ref_bar), rows(cos_h), rows(sin_h))

    def step(self, x_bar, act, ctrl, eta, *, ref_bar, cos_h, sin_h, noise_path, wind, drive):
        """One sample of the loop for a batch (steps 1-5 of the module docstring; the body of
        :meth:`sample`; complex-step safe and backend-generic: numpy or JAX arrays).

        Parameters
        ----------
        x_bar, act, ctrl, eta : arrays (batch, .)
            EOM deviation, actuator positions, controller and Dryden states.
        ref_bar : array (batch, 12)
            The reference relative to the moving trim; ``cos_h, sin_h`` (batch,) its heading's.
        noise_path : array (batch, 12)
            The physical sensor noise rotated into the path frame.
        wind : array (batch, 3)
            NED wind (m/s).
        drive : array (batch, nw)
            The Dryden filters' input ``B_w d_turb``.

        Returns
        -------
        (x_next, act_next, ctrl_next, eta_next), u_bar, tracking_error
        """
        err = self._to_path_frame(x_bar - ref_bar, cos_h, sin_h)
        measured = err + noise_path
        measured = set_last(measured, 8, _wrap_angle(measured[..., 8]))
        ctrl_next, command = self.controller.step(ctrl, measured)
        act_next = self._actuate(act, command)
        u_bar = self._forces(x_bar, act_next, wind, eta @ self._Cw.T)
        x_next = self._eom_step(x_bar, u_bar)
        return (x_next, act_next, ctrl_next, eta @ self._Aw.T + drive), u_bar, err

    def advance(self, state: LoopState, *, steps: int, fpa, heading, steady_wind,
                turbulence_noise, sensor_noise) -> tuple[LoopState, Segment]:
        """Run a batch of loops over ``steps`` samples.

        Parameters
        ----------
        state : LoopState
        steps : int
        fpa, heading : scalar, (batch,), (batch, steps) or (batch, n_points)
            Reference flight-path angle and heading (rad): constant, per sample, or control
            points spread linearly over the segment ``[0, steps dt]`` (``n_points != steps``).
        steady_wind : (batch, 3) or (batch, steps, 3)
            NED wind (m/s), held over the segment or given per sample.
        turbulence_noise : (batch, steps, 3)
            Dryden driving input ``d_turb`` per unit continuous-time intensity (the physical
            turbulence is :func:`physical_disturbance`'s ``sqrt(pi / dt) N(0, 1)``).
        sensor_noise : (batch, steps, 12)
            Measurement noise per unit sigma (scaled here by the sigmas).

        Returns
        -------
        (LoopState, Segment)
        """
        batch = state.x_bar.shape[0]
        steps = int(steps)
        if steps < 1:
            raise ShapeError(f"steps must be at least 1, got {steps}")
        ref_state, ref_seg, ref_bar, cos_h, sin_h = self._reference(state.reference, state.step, fpa, heading,
                                                                    batch, steps)
        wind = as_finite_array(steady_wind, "steady_wind")
        if wind.shape == (batch, 3):
            wind = np.repeat(wind[:, None], steps, axis=1)
        if wind.shape != (batch, steps, 3):
            raise ShapeError(f"steady_wind must have shape ({batch}, 3) or ({batch}, {steps}, 3), "
                             f"got {wind.shape}")
        turb = as_finite_array(turbulence_noise, "turbulence_noise")
        if turb.shape != (batch, steps, 3):
            raise ShapeError(f"turbulence_noise must have shape ({batch}, {steps}, 3), got {turb.shape}")
        noise = as_finite_array(sensor_noise, "sensor_noise")
        if noise.shape != (batch, steps, self.n_meas):
            raise ShapeError(f"sensor_noise must have shape ({batch}, {steps}, {self.n_meas}), "
                             f"got {noise.shape}")
        # The noise in the controller's error frame.
        noise_path = self._to_path_frame(noise * self.measurement_sigmas, cos_h, sin_h, wrap=False)
        drive = turb @ self._Bw.T

        carry = (state.x_bar, state.actuators, state.controller, state.dryden, state.diverged)
        inputs = (ref_bar, cos_h, sin_h, noise_path, wind, drive)
        (x_bar, act, ctrl, eta, diverged), (states, us, errs, acts, alive) = self._scan(carry, inputs)
        d = np.concatenate([wind, turb, noise], axis=2)
        new_state = LoopState(x_bar=x_bar, actuators=act, controller=ctrl, dryden=eta,
                              reference=ref_state, step=state.step + steps, diverged=diverged)
        return new_state, Segment(x_bar=states[..., :12], u_bar=us, tracking_error=errs, d=d, actuators=acts,
                                  reference=ref_seg, diverged=diverged.copy(), alive=alive, states=states)

    def sample(self, carry: tuple, inputs: tuple) -> tuple[tuple, tuple]:
        """:meth:`step` with the divergence rule: the body of :meth:`advance`'s time loop.

        ``carry = (x_bar, actuators, controller, dryden, diverged)`` (batch, .); ``inputs`` one
        sample of ``(ref_bar, cos_h, sin_h, noise_path, wind, drive)`` (see :meth:`step`). A row
        whose next state leaves :data:`DIVERGENCE_LIMITS` or whose ``u_bar`` is not finite is
        marked diverged and frozen from there on. Returns the next carry and the sample's
        ``(loop state [x_bar, actuators, controller, dryden], u_bar, tracking_error, actuators
        applied, alive)``; backend-generic (the numpy loop and the compiled one both run it:
        :mod:`lftgym.backend`).
        """
        x_bar, act, ctrl, eta, diverged = carry
        ref_bar, cos_h, sin_h, noise_path, wind, drive = inputs
        xp = array_namespace(x_bar, ref_bar)
        (x_next, act_next, ctrl_next, eta_next), u_bar, err = self.step(
            x_bar, act, ctrl, eta, ref_bar=ref_bar, cos_h=cos_h, sin_h=sin_h, noise_path=noise_path,
            wind=wind, drive=drive)
        bad = ~xp.all(xp.abs(x_next) < DIVERGENCE_LIMITS, axis=1)       # False for NaN and inf too
        bad = bad | ~xp.all(xp.isfinite(u_bar), axis=1)
        now = diverged | bad
        keep = now[:, None]
        following = (xp.where(keep, x_bar, x_next), xp.where(keep, act, act_next),
                     xp.where(keep, ctrl, ctrl_next), xp.where(keep, eta, eta_next), now)
        state = xp.concatenate([x_bar, act, ctrl, eta], axis=1)
        return following, (state, xp.where(xp.isfinite(u_bar), u_bar, 0.0), err, act_next, ~diverged)

    def simulate(self, *, x0_bar=None, steady_wind, fpa_points, heading_points, duration: float,
                 seed: int | None = None, interpolation: str = "linear") -> Flight:
        """Simulate a whole batch of flights from trim-relative initial states.

        Parameters
        ----------
        x0_bar : (batch, 12), optional
            Initial deviations (default zero).
        steady_wind : (batch, 3)
            Steady NED wind (m/s); its first axis fixes the batch size.
        fpa_points, heading_points : (batch, n_points)
            Control points of the flight-path-angle and heading histories over the horizon (rad).
        duration : float
            Horizon (s); ``round(duration / dt)`` samples.
        seed : int, optional
            Seed of the numpy Generator drawing turbulence and sensor noise.
        interpolation : {"linear", "constant"}
            How the control points are joined (:func:`~lftgym.systems.uas.reference.control_point_values`).
        """
        wind = as_finite_array(steady_wind, "steady_wind", ndim=2, last_dim=3)
        batch = wind.shape[0]
        if not (np.isfinite(duration) and duration >= self.dt):
            raise ConfigError(f"the duration must be at least one sample ({self.dt} s), got {duration!r}")
        steps = int(round(duration / self.dt))
        times = np.arange(steps) * self.dt
        histories = []
        for name, points in (("fpa_points", fpa_points), ("heading_points", heading_points)):
            points = as_finite_array(points, name, ndim=2)
            if points.shape[0] != batch:
                raise ShapeError(f"{name} must have shape ({batch}, n_points), got {points.shape}")
            histories.append(ref.control_point_values(points, times, steps * self.dt,
                                                      interpolation=interpolation))
        turb, noise = physical_disturbance(np.random.default_rng(seed), (batch, steps), self.dt)
        final, seg = self.advance(self.initial_state(batch, x0_bar), steps=steps, fpa=histories[0],
                                  heading=histories[1], steady_wind=wind, turbulence_noise=turb,
                                  sensor_noise=noise)
        return Flight(time=times, final=final, **{f.name: getattr(seg, f.name) for f in fields(Segment)})

    def linear_interconnection(self) -> StateSpace:
        """Everything but the EOM, linearised at trim with the reference at trim, as one LTI system.

        States ``[actuators (4), controller (7), Dryden (5)]`` (deviations); inputs
        ``[x_bar (12); d (18)]`` (d normalised as in the module docstring); output ``u_bar`` (6).
        Closing it with ``A_d, B_d`` of the linearised EOM gives the linear closed loop (the LFT's
        nominal part, Fig. 2/3).
        """
        c = self.controller.system
        Aa, Ba, Fx, Fa, Fw = self._Aa, self._Ba, self._Fx, self._Fa, self._Fw
        nc, nw = c.n, self._Aw.shape[0]
        n = 4 + nc + nw
        A = np.zeros((n, n))
        A[:4, :4] = Aa
        A[:4, 4:4 + nc] = Ba @ c.C
        A[4:4 + nc, 4:4 + nc] = c.A
        A[4 + nc:, 4 + nc:] = self._Aw
        nm, sigma = self.n_meas, self.measurement_sigmas      # d's noise channels: per unit sigma
        B = np.zeros((n, 12 + 6 + nm))
        B[:4, :12] = Ba @ c.D
        B[:4, 18:] = Ba @ c.D * sigma
        B[4:4 + nc, :12] = c.B
        B[4:4 + nc, 18:] = c.B * sigma
        B[4 + nc:, 15:18] = self._Bw
        C = np.hstack([Fa @ Aa, Fa @ Ba @ c.C, Fw @ self._Cw])
        D = np.zeros((6, 12 + 6 + nm))
        D[:, :12] = Fx + Fa @ Ba @ c.D
        D[:, 12:15] = Fw @ self._Wrot
        D[:, 18:] = Fa @ Ba @ c.D * sigma
        return StateSpace(A, B, C, D, self.dt)

    def linear_closed_loop(self) -> StateSpace:
        """The discrete closed loop at trim: linearised EOM closed with :meth:`linear_interconnection`.

        States ``[x_bar (12); interconnection (16)]``, input ``d``, output ``x_bar``.
        """
        Ad, Bd = discrete_eom(self.trim, self.dt)
        ic = self.linear_interconnection()
        Bx, Bd_ = ic.B[:, :12], ic.B[:, 12:]
        Dx, Dd = ic.D[:, :12], ic.D[:, 12:]
        A = np.block([[Ad + Bd @ Dx, Bd @ ic.C], [Bx, ic.A]])
        B = np.vstack([Bd @ Dd, Bd_])
        C = np.hstack([np.eye(12), np.zeros((12, ic.n))])
        return StateSpace(A, B, C, np.zeros((12, B.shape[1])), self.dt)
