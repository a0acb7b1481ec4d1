"""Reference trajectory of the UAS closed loop from flight-path-angle and heading histories.

The paper's case study tracks "a parameter-varying flight trajectory" whose parameters are the
flight-path angle (FPA) and the radius of curvature (ROC), the ROC "obtained from the desired
heading angle history" (Section VI-1). Here the histories are given as control points over the
horizon (piecewise linear or piecewise constant), sampled at the closed loop's sample times, and
turned into

- the heading rate, by a backward difference of the sampled heading (causal; exact on linear
  pieces), and the radius of curvature ``R = Va cos(gamma) / heading_rate``;
- the reference position, by integrating the trim ground velocity rotated to the reference
  flight-path angle and heading (trapezoidal rule between samples), so that the reference at
  trim (FPA and heading of the trim, zero rate) is exactly the moving trim position;
- the reference EOM state (body rates, body velocity, Euler angles, position) of a coordinated
  turn at that FPA and turn rate, which the tracking controller feeds back against.

Everything is causal: :func:`advance` takes the samples of one segment and a
:class:`ReferenceState` and returns the state after it, so a reference can be extended segment
by segment by a falsification environment.

The state relative to the path (:func:`relative_state`) is what the models are scheduled on:
the heading relative to the reference heading and the position in the path frame, the other
states as they are. Why that is the state of the EOM a model needs: with ``R(phi, theta, psi)``
the body-to-NED rotation and ``R_z(a)`` the rotation by ``a`` about the vertical,
``R(phi, theta, psi) = R_z(psi) R_y(theta) R_x(phi)``, so

    ``R_z(psi_ref)' R(phi, theta, psi) = R_z(psi - psi_ref) R_y(theta) R_x(phi) = R(phi, theta, psi - psi_ref)``.

Gravity in body axes, ``R(phi, theta, psi)' [0, 0, g]``, depends on ``phi, theta`` only; the
Euler kinematics ``(phi', theta', psi')`` do not contain ``psi``; the forces and moments depend
on the air-relative velocity in body axes, where the NED wind enters as ``R(phi, theta, psi)' w``
(the same as ``R(phi, theta, psi - psi_ref)' R_z(psi_ref)' w``). So every equation but the position
kinematics ``p' = R(phi, theta, psi) v`` is invariant to a rotation of the whole flight about the
vertical, and those read, in the path frame, ``R_z(psi_ref)' p' = R(phi, theta, psi - psi_ref) v``:
the EOM with ``psi - psi_ref`` in place of ``psi``. The frame of a reference that turns rotates at
``psi_ref'``, which adds ``-psi_ref' e_z x p_rel`` to the derivative of the path-frame position
``p_rel = R_z(psi_ref)' (p - p_ref)`` (and the reference's own motion): terms that the
time-invariant model of the EOM does not have, and which its falsified modelling error ``Delta_E``
has to cover. The controller already tracks in the path frame, so a flight and the same flight
rotated about the vertical (reference heading, steady wind and initial state turned by the same
angle) have the same relative states, inputs and tracking errors, to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.errors import ConfigError, ShapeError
from lftgym.systems.uas.eom import eom_derivative
from lftgym.systems.uas.trim import Trim

INTERPOLATIONS = ("linear", "constant")


def control_point_values(points, times, duration: float, *, interpolation: str = "linear") -> np.ndarray:
    """Sample control-point histories at given times.

    Parameters
    ----------
    points : array, shape (batch, n_points)
        Control points over ``[0, duration]``. ``"linear"``: the points sit at
        ``t_i = i duration / (n_points - 1)`` and are joined linearly (one point: constant).
        ``"constant"``: the horizon is cut into ``n_points`` equal pieces, each with its value.
    times : array, shape (steps,)
        Sample times (values beyond the horizon hold the last point).
    duration : float
        Length of the horizon (s).
    interpolation : {"linear", "constant"}

    Returns
    -------
    array, shape (batch, steps)
    """
    points = as_finite_array(points, "control points", ndim=2)
    times = np.asarray(times, dtype=float)
    if interpolation not in INTERPOLATIONS:
        raise ConfigError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if not duration > 0:
        raise ConfigError(f"the duration must be positive, got {duration}")
    n_points = points.shape[1]
    if n_points < 1:
        raise ShapeError("at least one control point is needed per history")
    if interpolation == "constant" or n_points == 1:
        index = np.clip(np.floor(times / duration * n_points).astype(int), 0, n_points - 1)
        return points[:, index]
    s = np.clip(times / duration * (n_points - 1), 0.0, n_points - 1)
    i = np.minimum(np.floor(s).astype(int), n_points - 2)
    frac = s - i
    return points[:, i] * (1.0 - frac) + points[:, i + 1] * frac


@dataclass(frozen=True)
class ReferenceState:
    """Where the reference stands after the last sample it has seen (arrays over the batch).

    Attributes
    ----------
    position : array (batch, 3)
        Reference NED position at the last sample.
    fpa, heading : arrays (batch,)
        Flight-path angle and heading at the last sample (rad).
    started : array (batch,) of bool
        Whether a sample has been seen (the first sample has no predecessor: its heading rate is
        zero and its position is the start position).
    """

    position: np.ndarray
    fpa: np.ndarray
    heading: np.ndarray
    started: np.ndarray


@dataclass(frozen=True)
class ReferenceSegment:
    """Reference histories over one segment (arrays (batch, steps, ...)).

    ``state`` is the reference EOM state (12, order of ``STATE_NAMES``); ``radius`` the radius of
    curvature (m, ``inf`` on straight pieces).
    """

    fpa: np.ndarray
    heading: np.ndarray
    heading_rate: np.ndarray
    radius: np.ndarray
    position: np.ndarray
    state: np.ndarray


def initial_reference(trim: Trim, batch: int) -> ReferenceState:
    """The reference before its first sample: at the trim position (the origin)."""
    return ReferenceState(position=np.tile(trim.x[9:12], (batch, 1)),
                          fpa=np.full(batch, trim.flight_path_angle), heading=np.zeros(batch),
                          started=np.zeros(batch, dtype=bool))


def ground_velocity(trim: Trim, fpa, heading) -> np.ndarray:
    """Trim ground velocity rotated by ``fpa - trim fpa`` (pitch) and ``heading`` (yaw), (..., 3).

    At the trim's FPA and zero heading this is the trim position rate, so the reference at trim
    follows the moving trim point exactly.
    """
    vn, ve, vd = eom_derivative(trim.x, trim.u)[9:12]
    dg = np.asarray(fpa) - trim.flight_path_angle
    cg, sg = np.cos(dg), np.sin(dg)
    # Pitch up by dg in the vertical plane (down is positive), then turn by the heading.
    vn1, vd1 = vn * cg + vd * sg, -vn * sg + vd * cg
    ch, sh = np.cos(heading), np.sin(heading)
    return np.stack([vn1 * ch - ve * sh, vn1 * sh + ve * ch, np.broadcast_to(vd1, ch.shape)], axis=-1)


def reference_states(trim: Trim, fpa, heading, heading_rate, position, *, gravity: float = 9.81) -> np.ndarray:
    """Reference EOM state of a coordinated turn at constant FPA and turn rate, shape (..., 12).

    Bank ``phi = atan(Va cos(gamma) psi' / g)``, pitch ``theta = theta_trim + gamma - gamma_trim``,
    heading ``psi``; body velocity that of the trim; body rates from the Euler kinematics with
    ``phi' = theta' = 0``: ``p = -psi' sin(theta)``, ``q = psi' sin(phi) cos(theta)``,
    ``r = psi' cos(phi) cos(theta)``.
    """
    fpa, heading, rate = np.broadcast_arrays(np.asarray(fpa, float), np.asarray(heading, float),
                                             np.asarray(heading_rate, float))
    phi = np.arctan(trim.airspeed * np.cos(fpa) * rate / gravity)
    theta = trim.x[7] + fpa - trim.flight_path_angle
    out = np.empty(fpa.shape + (12,))
    out[..., 0] = -rate * np.sin(theta)
    out[..., 1] = rate * np.sin(phi) * np.cos(theta)
    out[..., 2] = rate * np.cos(phi) * np.cos(theta)
    out[..., 3:6] = trim.x[3:6]
    out[..., 6] = phi
    out[..., 7] = theta
    out[..., 8] = heading
    out[..., 9:12] = position
    return out


def advance(trim: Trim, state: ReferenceState, fpa, heading, dt: float
            ) -> tuple[ReferenceState, ReferenceSegment]:
    """Extend the reference over one segment of samples.

    Parameters
    ----------
    trim : Trim
        The trim condition (airspeed, trim attitude and velocity).
    state : ReferenceState
        The reference after the previous segment (:func:`initial_reference` at the start).
    fpa, heading : arrays, shape (batch, steps)
        Reference flight-path angle and heading at the segment's samples (rad).
    dt : float
        Sample time (s).

    Returns
    -------
    (ReferenceState, ReferenceSegment)
    """
    fpa = np.asarray(fpa, dtype=float)
    heading = np.asarray(heading, dtype=float)
    batch = state.position.shape[0]
    if fpa.ndim != 2 or fpa.shape != heading.shape or fpa.shape[0] != batch:
        raise ShapeError(f"fpa and heading must both have shape (batch={batch}, steps), got "
                         f"{fpa.shape} and {heading.shape}")
    prev_heading = np.where(state.started, state.heading, heading[:, 0])
    prev_fpa = np.where(state.started, state.fpa, fpa[:, 0])
    full_heading = np.concatenate([prev_heading[:, None], heading], axis=1)
    full_fpa = np.concatenate([prev_fpa[:, None], fpa], axis=1)
    rate = np.diff(full_heading, axis=1) / dt
    velocity = ground_velocity(trim, full_fpa, full_heading)
    increments = 0.5 * dt * (velocity[:, 1:] + velocity[:, :-1])
    increments[:, 0] *= state.started[:, None]   # the very first sample sits at the start
    position = state.position[:, None, :] + np.cumsum(increments, axis=1)
    states = reference_states(trim, fpa, heading, rate, position)
    with np.errstate(divide="ignore"):
        radius = np.where(rate != 0, trim.airspeed * np.cos(fpa) / np.abs(rate), np.inf)
    new_state = ReferenceState(position=position[:, -1], fpa=fpa[:, -1], heading=heading[:, -1],
                               started=np.ones(batch, dtype=bool))
    return new_state, ReferenceSegment(fpa=fpa, heading=heading, heading_rate=rate, radius=radius,
                                       position=position, state=states)


def relative_state(x_bar, tracking_error) -> np.ndarray:
    """The EOM state deviation relative to the path (module docstring), shape (..., 12).

    ``x_bar`` with its heading and position entries replaced by those of the noise-free tracking
    error ``T_ref (x - x_ref)`` of the closed loop: ``psi - psi_ref`` wrapped to ``[-pi, pi)``, and
    the position relative to the reference in the path frame, ``R_z(psi_ref)' (p - p_ref)``. On a
    straight reference at heading 0 and the trim flight-path angle (the error envs' scenario) it
    is ``x_bar`` itself, since that reference moves with the trim.

    Parameters
    ----------
    x_bar : array (..., 12)
        State deviation from the moving trim (:attr:`lftgym.systems.uas.closed_loop.Segment.x_bar`).
    tracking_error : array (..., 12)
        ``Segment.tracking_error`` of the same samples.
    """
    x_bar, tracking_error = np.asarray(x_bar, float), np.asarray(tracking_error, float)
    if x_bar.shape != tracking_error.shape or x_bar.shape[-1:] != (12,):
        raise ShapeError(f"x_bar and tracking_error must have one shape (..., 12), got {x_bar.shape} "
                         f"and {tracking_error.shape}")
    return np.concatenate([x_bar[..., :8], tracking_error[..., 8:]], axis=-1)
