"""The UAS error pair: the nonlinear closed loop against the model closed loop (the case study's eq. (14)).

Also the pieces the UAS environments share (the Coverage env uses them too): the envelope columns
of the EOM variables, absolute values from deviations, the run's common noise and the segment call.
The UAS case study is imported only when a pair is built.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lftgym.envs.pairs import ErrorPair, PairSegment, Scheduling, default_scheduling
from lftgym.errors import ConfigError, ShapeError
from lftgym.polylpv import PolyLPV


UAS_SIGNALS = ("wind_n", "wind_e", "wind_d", "fpa", "heading")
#: default search box of the UAS signals: steady wind (m/s) as in the default envelope's
#: scenarios (horizontal up to 3 m/s), FPA and heading (rad) moderate enough that the default
#: tracking controller follows segment-to-segment changes (wider boxes make many runs diverge)
UAS_BOUNDS = {"wind_n": (-3.0, 3.0), "wind_e": (-3.0, 3.0), "wind_d": (-1.0, 1.0),
              "fpa": (-0.05, 0.05), "heading": (-0.2, 0.2)}


def uas_envelope_columns(envelope) -> np.ndarray:
    """Columns of ``z = [x (12); u (6)]`` (absolute EOM states and inputs) of each envelope variable."""
    from lftgym.systems.uas.eom import INPUT_NAMES, STATE_NAMES
    names = list(STATE_NAMES + INPUT_NAMES)
    unknown = [n for n in envelope.names if n not in names]
    if unknown:
        raise ConfigError(f"envelope variable(s) {unknown} are not UAS EOM states or inputs {names}")
    return np.array([names.index(n) for n in envelope.names])


def uas_absolute(loop, x_bar: np.ndarray, u_bar: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The envelope variables (absolute values, columns ``cols`` of ``[x; u]``) from deviations."""
    z = np.concatenate([x_bar + loop.trim.x, u_bar + loop.trim.u], axis=-1)
    return z[..., cols]


def uas_draw_noise(rng: np.random.Generator, horizon: int, n_meas: int) -> dict[str, np.ndarray]:
    """Standard normal turbulence (horizon, 3) and sensor noise (horizon, n_meas) of one run."""
    return {"turbulence": rng.standard_normal((horizon, 3)),
            "sensor": rng.standard_normal((horizon, n_meas))}


def uas_advance(loop, state, start: int, steps: int, *, fpa, heading, steady_wind, noise):
    """``loop.advance`` over samples ``start .. start + steps`` with the run's common noise."""
    batch, window = state.batch, slice(start, start + steps)
    return loop.advance(dataclasses.replace(state, step=start), steps=steps, fpa=fpa, heading=heading,
                        steady_wind=steady_wind,
                        turbulence_noise=np.broadcast_to(noise["turbulence"][window], (batch, steps, 3)),
                        sensor_noise=np.broadcast_to(noise["sensor"][window], (batch, steps, loop.n_meas)))


def uas_default_envelope():
    """The case study's envelope H (:func:`lftgym.systems.uas.default_envelope`)."""
    from lftgym.systems.uas.envelope import default_envelope
    return default_envelope()


class UASPair(ErrorPair):
    """The nonlinear UAS closed loop against the model closed loop that the IQC analysis sees.

    The reference is ``ClosedLoop()`` (nonlinear EOM, aerodynamics, propulsion, actuators); the
    model is ``ClosedLoop(eom_step=..., linear_subsystems=True)``: the EOM replaced by its
    discrete linearisation ``A_d x_bar + B_d u_bar`` (``model="linear"``, m = 0) or by a PolyLPV
    stepped quasi-LPV (``rho = scheduling(x_bar, u_bar)`` from the model's own state), and the
    other subsystems linearised at trim; same controller, wind filters and sensors. Both are
    driven by the same steady wind, turbulence and sensor noise and the same reference maneuver;
    the output is ``x_bar`` and ``d`` is the closed loop's scaled disturbance (18 channels).

    Signals: ``wind_n, wind_e, wind_d`` (steady NED wind, m/s; run constants set by the first
    action) and ``fpa, heading`` (reference flight-path angle and heading, rad; start at the
    trim values and, by default, are interpolated linearly between control points, so the turn
    rate stays finite). The wind is held over each closed-loop segment call; with the default
    run-constant wind it is steady over the whole run. Turbulence and sensor noise: standard normal sequences drawn once per run from
    the environment's generator at the loop's fixed intensity (common to all rows).

    Parameters
    ----------
    airspeed, dt, turbulence :
        As for :class:`lftgym.systems.uas.closed_loop.ClosedLoop`.
    model : "linear" or PolyLPV
        The EOM model (a PolyLPV with nx = 12, nu = 6 acting on deviations).
    scheduling : callable, optional
        ``(x_bar, u_bar) -> rho``; default: the deviations named by the PolyLPV's parameters.
    envelope : Envelope, optional
        The envelope H over absolute EOM states and inputs (default
        :func:`lftgym.systems.uas.default_envelope`): the observation maps its state variables
        onto [-1, 1] and ``left_envelope`` flags reference samples outside it.
    """

    def __init__(self, *, airspeed: float = 25.0, dt: float = 0.02, turbulence="light",
                 model: str | PolyLPV = "linear", scheduling: Scheduling | None = None,
                 envelope=None) -> None:
        from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
        from lftgym.systems.uas.eom import INPUT_NAMES, STATE_NAMES
        self.reference = ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence)
        if isinstance(model, str):
            if model != "linear":
                raise ConfigError(f"unknown model {model!r}; use 'linear' or a PolyLPV")
            step = linear_eom_step(airspeed, dt)
        elif isinstance(model, PolyLPV):
            if model.nx != 12 or model.nu != 6:
                raise ShapeError(f"the PolyLPV must model the EOM (nx=12, nu=6), got nx={model.nx}, "
                                 f"nu={model.nu}")
            rho = scheduling or default_scheduling(model, STATE_NAMES + INPUT_NAMES)
            step = lambda x, u: model.step(x, u, rho(x, u))[0]  # noqa: E731
        else:
            raise ConfigError(f"model must be 'linear' or a PolyLPV, got {type(model).__name__}")
        self.model = ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence, eom_step=step,
                                linear_subsystems=True)
        self.dt = self.reference.dt
        self.signal_names = UAS_SIGNALS
        self.default_bounds = dict(UAS_BOUNDS)
        self.initial_values = {"fpa": float(self.reference.trim.flight_path_angle), "heading": 0.0}
        self.constant_signals = ("wind_n", "wind_e", "wind_d")
        self.default_interpolation = "linear"       # a held heading would jump: infinite turn rate
        self.envelope = uas_default_envelope() if envelope is None else envelope
        self._cols = uas_envelope_columns(self.envelope)
        self._states = self._cols < 12
        self._half = np.maximum(0.5 * self.envelope.width, 1e-12)
        self.obs_dim = 2 * int(self._states.sum())

    def draw_noise(self, rng, horizon):
        return uas_draw_noise(rng, horizon, self.reference.n_meas)

    def initial(self, batch):
        return {"ref": self.reference.initial_state(batch), "mod": self.model.initial_state(batch)}

    def _run(self, loop, state, signals, start, noise):
        return uas_advance(loop, state, start, signals.shape[1], fpa=signals[:, :, 3],
                           heading=signals[:, :, 4], steady_wind=signals[:, :, :3].mean(axis=1),
                           noise=noise)

    def advance(self, state, signals, start, noise):
        ref_state, ref_seg = self._run(self.reference, state["ref"], signals, start, noise)
        mod_state, mod_seg = self._run(self.model, state["mod"], signals, start, noise)
        z = uas_absolute(self.reference, ref_seg.x_bar, ref_seg.u_bar, self._cols)
        left = ~np.all((z >= self.envelope.lower) & (z <= self.envelope.upper), axis=(1, 2))
        return ({"ref": ref_state, "mod": mod_state},
                PairSegment(ref_seg.x_bar - mod_seg.x_bar, ref_seg.d, ref_seg.diverged | mod_seg.diverged,
                            left))

    def observe(self, state):
        cols, trim = self._cols[self._states], self.reference.trim.x
        center, half = self.envelope.center[self._states], self._half[self._states]
        return np.concatenate([(state["ref"].x_bar[:, cols] + trim[cols] - center) / half,
                               (state["mod"].x_bar[:, cols] + trim[cols] - center) / half], axis=1)
