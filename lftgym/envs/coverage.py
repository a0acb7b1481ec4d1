"""The Coverage environment: spread the nonlinear UAS closed loop over the envelope (Section VI-2)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lftgym._checks import check_names, check_number
from lftgym.envelope import Envelope
from lftgym.envs.base import FalsificationEnv, SegmentResult
from lftgym.envs.uas_pair import (UAS_BOUNDS, UAS_SIGNALS, uas_absolute, uas_advance, uas_default_envelope,
                                  uas_draw_noise, uas_envelope_columns)
from lftgym.envs.signals import SignalSet
from lftgym.errors import ConfigError

#: states whose initial deviation is searched by default (positions only shift the path)
DEFAULT_INITIAL_STATES = ("p", "q", "r", "u", "v", "w", "phi", "theta", "psi")
#: standard gravity (m/s^2), for the turn rate of a coordinated turn
GRAVITY = 9.81


def coverage_bounds(envelope, trim) -> dict[str, tuple[float, float]]:
    """Default search boxes of the manoeuvre signals of the Coverage env, derived from H.

    The steady wind as :data:`~lftgym.envs.uas_pair.UAS_BOUNDS`. The flight-path angle: the
    trim FPA plus the pitch attitudes H allows about trim, ``theta_bounds - theta_trim`` (in a
    steady climb or descent at the trim angle of attack, ``theta = alpha + gamma``). The turn
    rate: that of a steady coordinated turn at the smaller of H's two bank-angle bounds,
    ``psi_dot = g tan(phi) / V``. So the steady parts of a manoeuvre stay inside H's pitch and
    bank ranges; their transients, and the heading relative to the path (the lag of a turn, the
    crab angle in a cross wind), are left to the search (samples outside H do not count in the
    spread).

    Parameters
    ----------
    envelope : Envelope
        The envelope H (absolute EOM states and inputs).
    trim : Trim
        The operating point (:func:`lftgym.systems.uas.trim`).
    """
    bounds = envelope.bounds()
    phi = min(abs(b) for b in bounds["phi"]) if "phi" in bounds else np.pi / 4
    rate = GRAVITY * np.tan(phi) / trim.airspeed
    gamma0, theta0 = float(trim.flight_path_angle), float(trim.x[7])
    lo, hi = bounds.get("theta", (theta0 - np.pi / 18, theta0 + np.pi / 18))
    return {**{n: UAS_BOUNDS[n] for n in ("wind_n", "wind_e", "wind_d")},
            "fpa": (gamma0 + lo - theta0, gamma0 + hi - theta0), "turn_rate": (-rate, rate)}


#: states negated in the lateral mirror image of a run (body y axis reversed)
LATERAL_STATES = ("p", "r", "v", "phi", "psi", "pe")


class Coverage(FalsificationEnv):
    """Guided closed-loop simulations that spread the samples of the UAS over the envelope.

    ## Description

    The nonlinear UAS closed loop (``ClosedLoop()``) flies from a searched non-zero initial
    deviation ``x_bar(0)``, with a searched steady wind and searched flight-path-angle and heading
    histories; turbulence and sensor noise come from the environment's generator (common random
    numbers, fixed by ``noise_seed``). The state of a sample is the one relative to the path
    (:func:`lftgym.systems.uas.reference.relative_state`: the heading relative to the reference
    heading, the position in the path frame), which is what H bounds and the models are scheduled
    on. The objective is the paper's spread
    ``V = sum_{samples j in H} sum_i (x_bar_ij / w_i)^2``: the squared deviations from trim of the
    envelope's state variables (relative to the path), each normalised by its envelope width
    ``w_i = upper_i - lower_i`` (so that states in rad, rad/s and m/s weigh alike; the paper's
    ``V_i`` is the unnormalised sum), summed over the samples that lie inside the envelope H (all
    its state and input bounds); samples outside H are removed, as in Section VI-2. The final
    ``info["samples"]`` holds the in-envelope samples ``x_bar`` (n, 12; relative to the path) and
    ``u_bar`` (n, 6) for a coverage database, with ``psi_ref`` (n,): the reference heading (the
    absolute heading is ``psi_ref`` plus ``x_bar``'s), and ``step`` (n,): each sample's index in the
    simulation (so that increments are taken only between samples consecutive in time, not across
    a stretch outside H).

    ## Action Space

    ``Box(-1, 1, (n_signals * points,), float32)`` over the signals ``x0_<state>`` (initial
    deviation; run constants set by the first action), ``wind_n, wind_e, wind_d`` (steady NED
    wind, m/s; run constants), ``fpa`` (rad, from the trim value) and either ``turn_rate``
    (rad/s, the default: the reference heading is its integral from the trim heading 0, so a run
    turns as far as it likes at a bounded rate; H bounds the heading relative to the path, not the
    heading) or ``heading`` (rad, the heading itself), per segment. The entries of run constants in later actions have no effect.

    ## Observation Space

    ``Box(float32)``: the envelope's state variables (the heading relative to the reference's last
    heading) mapped onto [-1, 1] (clipped to [-10, 10]), the time fraction, ``log1p(V)`` and the fraction of samples so far inside H.

    ## Rewards

    The increase of ``V`` over the step; they sum to the objective.

    ## Episode End

    After ``n_segments`` steps, or early when the loop diverges (``V`` then keeps its value after
    the last finite segment). Never truncates.

    ## Arguments

    - ``n_segments`` (10), ``segment_steps`` (25), ``points`` (1), ``interpolation`` ("linear").
    - ``airspeed`` (25), ``dt`` (0.02), ``turbulence`` ("light"): the closed loop.
    - ``envelope``: the envelope H over absolute EOM states and inputs (default
      :func:`lftgym.systems.uas.default_envelope`).
    - ``initial_states``: states whose initial deviation is searched (default: all but positions);
      their default box is ``initial_fraction`` (0.25) of the envelope about trim.
    - ``signals``: mapping name -> (lower, upper) replacing the default boxes (names
      ``x0_<state>``, ``wind_n``, ``wind_e``, ``wind_d``, ``fpa``, ``turn_rate`` or ``heading``);
      a signal left out is not searched and held at 0 (trim). Default boxes from H
      (:func:`coverage_bounds`): the steady wind of :data:`~lftgym.envs.uas_pair.UAS_BOUNDS`, the
      FPA of H's pitch range about trim, the turn rate of a coordinated turn at H's bank bound.
    - ``mirror`` (False): fly the lateral mirror image of the searched manoeuvre: initial
      deviations of :data:`LATERAL_STATES`, the east wind and the turn rate (or heading) negated.
      The airframe is laterally symmetric up to the propeller, so the mirror image of a run that
      spreads to one side spreads about as far to the other.
    - ``noise_seed`` (0).
    """

    def __init__(self, *, n_segments: int = 10, segment_steps: int = 25, airspeed: float = 25.0,
                 dt: float = 0.02, turbulence="light", envelope=None,
                 initial_states: Sequence[str] = DEFAULT_INITIAL_STATES, initial_fraction: float = 0.25,
                 signals: Mapping[str, Sequence[float]] | None = None, points: int = 1,
                 interpolation: str = "linear", mirror: bool = False, noise_seed: int | None = 0) -> None:
        from lftgym.systems.uas.closed_loop import ClosedLoop
        from lftgym.systems.uas.eom import STATE_NAMES
        # the cheap checks before the closed loop (and its trim) is built
        if envelope is not None and not isinstance(envelope, Envelope):
            raise ConfigError(f"envelope must be an lftgym.Envelope over UAS states and inputs (or None for "
                              f"the default), got {type(envelope).__name__} {envelope!r:.40}")
        check_number(airspeed, "airspeed", low=0.0, open_low=True)
        check_number(dt, "dt", low=0.0, open_low=True)
        initial_fraction = check_number(initial_fraction, "initial_fraction", low=0.0, high=1.0)
        initial_states = check_names(initial_states, "initial_states")
        unknown = [s for s in initial_states if s not in STATE_NAMES]
        if unknown:
            raise ConfigError(f"unknown initial state(s) {unknown}; the UAS states are {list(STATE_NAMES)}")
        if not isinstance(mirror, bool):
            raise ConfigError(f"mirror must be True or False, got {type(mirror).__name__} {mirror!r}")
        self.loop = ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence)
        self.envelope = uas_default_envelope() if envelope is None else envelope
        self._cols = uas_envelope_columns(self.envelope)
        self._states = self._cols < 12
        trim = self.loop.trim.x
        bounds = self.envelope.bounds()
        defaults = {}
        for name in initial_states:
            i = STATE_NAMES.index(name)
            if name in bounds:                   # a fraction of the envelope, about trim
                lo, hi = bounds[name]
                defaults[f"x0_{name}"] = (initial_fraction * (lo - trim[i]), initial_fraction * (hi - trim[i]))
            else:
                defaults[f"x0_{name}"] = (-initial_fraction, initial_fraction)
        defaults.update(coverage_bounds(self.envelope, self.loop.trim))
        self.mirror = mirror
        self._lateral = [STATE_NAMES.index(n) for n in LATERAL_STATES]
        allowed = tuple(f"x0_{s}" for s in STATE_NAMES) + UAS_SIGNALS + ("turn_rate",)
        constants = tuple(n for n in allowed if n.startswith("x0_")) + ("wind_n", "wind_e", "wind_d")
        chosen = defaults if signals is None else signals
        if "heading" in chosen and "turn_rate" in chosen:
            raise ConfigError("search either the heading or the turn rate of the reference, not both")
        signal_set = SignalSet.from_bounds(
            chosen, allowed=allowed, constant=constants,
            initial={"fpa": float(self.loop.trim.flight_path_angle), "heading": 0.0, "turn_rate": 0.0},
            segment_steps=segment_steps, points=points, interpolation=interpolation)
        self._x0_cols = [(j, STATE_NAMES.index(n[3:])) for j, n in enumerate(signal_set.names)
                         if n.startswith("x0_")]
        self._signal_cols = {n: signal_set.names.index(n) for n in UAS_SIGNALS + ("turn_rate",)
                             if n in signal_set.names}
        x_cols = self._cols[self._states]
        self._weights = 1.0 / np.maximum(self.envelope.width[self._states], 1e-12) ** 2
        self._x_cols = x_cols
        # observation: the envelope's state variables mapped onto [-1, 1] (fixed per env)
        self._obs_trim = trim[x_cols]
        self._obs_center = self.envelope.center[self._states]
        self._obs_half = np.maximum(0.5 * self.envelope.width[self._states], 1e-12)
        super().__init__(signals=signal_set, n_segments=n_segments, obs_state_dim=x_cols.size,
                         n_norms=2, noise_seed=noise_seed, collect_samples=True)

    def deviation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the envelope's state variables as deviations from trim."""
        return (self.envelope.lower[self._states] - self._obs_trim,
                self.envelope.upper[self._states] - self._obs_trim)

    def _draw_noise(self, rng):
        return uas_draw_noise(rng, self.horizon, self.loop)

    def _initial(self, batch):
        return self.loop.initial_state(batch)

    def _signal(self, values, name):
        col = self._signal_cols.get(name)
        return np.zeros(values.shape[:2]) if col is None else values[:, :, col]

    def _advance(self, state, values, segment, noise):
        from lftgym.systems.uas.reference import relative_state
        batch, steps = values.shape[:2]
        if segment == 0:
            x0 = np.zeros((batch, 12))
            for j, i in self._x0_cols:
                x0[:, i] = values[:, 0, j]
            if self.mirror:
                x0[:, self._lateral] *= -1.0
            state = self.loop.initial_state(batch, x0)
        sign = -1.0 if self.mirror else 1.0
        wind = np.stack([self._signal(values, n)[:, 0] for n in ("wind_n", "wind_e", "wind_d")], axis=1)
        wind[:, 1] *= sign
        heading = sign * self._signal(values, "heading")
        if "turn_rate" in self._signal_cols:       # heading(k) = heading(k-1) + dt * turn_rate(k)
            heading = state.reference.heading[:, None] + sign * self.loop.dt * np.cumsum(
                self._signal(values, "turn_rate"), axis=1)
        start = segment * self.segment_steps
        state, seg = uas_advance(self.loop, state, start, steps, fpa=self._signal(values, "fpa"),
                                 heading=heading, steady_wind=wind, noise=noise)
        x_rel = relative_state(seg.x_bar, seg.tracking_error)
        z = uas_absolute(self.loop, x_rel, seg.u_bar, self._cols)
        inside = np.all((z >= self.envelope.lower) & (z <= self.envelope.upper), axis=2)
        spread = np.sum(x_rel[:, :, self._x_cols] ** 2 * self._weights, axis=2)
        sums = {"spread": np.sum(np.where(inside, spread, 0.0), axis=1),
                "inside": inside.sum(axis=1).astype(float), "samples": np.full(batch, float(steps))}
        result = SegmentResult(sums, seg.diverged, ~inside.all(axis=1),
                               samples={"x_bar": x_rel, "u_bar": seg.u_bar, "psi_ref": seg.reference.heading,
                                        "step": np.broadcast_to(start + np.arange(steps), (batch, steps))},
                               keep=inside)
        return state, result

    def _objective(self, sums):
        fraction = sums["inside"] / np.maximum(sums["samples"], 1.0)
        return sums["spread"].copy(), {"spread": sums["spread"].copy(), "n_inside": sums["inside"].copy(),
                                       "fraction_inside": fraction}

    def _observe_state(self, state):
        trim, center, half = self._obs_trim, self._obs_center, self._obs_half
        x = state.x_bar.copy()
        x[:, 8] = np.angle(np.exp(1j * (x[:, 8] - state.reference.heading)))   # relative to the path
        return (x[:, self._x_cols] + trim - center) / half

    def _norm_features(self, sums, batch):
        if not sums:
            return np.zeros((batch, 2))
        return np.stack([np.log1p(sums["spread"]), sums["inside"] / self.horizon], axis=1)
