"""The UAS pairs: the nonlinear closed loop against a model closed loop (eq. (14)), or alone.

What is searched is the closed loop's normalised disturbance ``d`` itself (18 channels, units in
:mod:`lftgym.systems.uas.closed_loop`), over a fixed, stated scenario: straight-and-level flight
at trim (reference flight-path angle and heading held at their trim values). The envelope H is
a constraint (:mod:`lftgym.envs.base`): a run counts up to its last sample with the reference
loop inside H and, for an LPV model, the model's scheduling inside the bounds the IQC analysis is
given.

Also the pieces the UAS environments share (the Coverage env uses them too): the envelope columns
of the EOM variables, absolute values from deviations, the run's physical noise and the segment
call. The UAS case study is imported only when a pair is built.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

from lftgym.backend import traceable, use_compiled
from lftgym.envs.pairs import ErrorPair, PairSegment, Scheduling, default_scheduling
from lftgym.errors import ConfigError, ShapeError
from lftgym.polylpv import PolyLPV


#: the Coverage env's manoeuvre signals and their default boxes: steady wind (m/s) as in the
#: default envelope's scenarios (horizontal up to 3 m/s), FPA and heading (rad) moderate enough
#: that the default tracking controller follows segment-to-segment changes
UAS_SIGNALS = ("wind_n", "wind_e", "wind_d", "fpa", "heading")
UAS_BOUNDS = {"wind_n": (-3.0, 3.0), "wind_e": (-3.0, 3.0), "wind_d": (-1.0, 1.0),
              "fpa": (-0.05, 0.05), "heading": (-0.2, 0.2)}

#: the kinds of UAS pair (see :class:`UASPair`)
PAIR_KINDS = ("iqc", "eom", "gain")


def edge_amplitudes(loop, envelope, *, n_freq: int = 400) -> np.ndarray:
    """Per disturbance channel, the amplitude that takes the linear loop to the edge of H.

    For channel ``i`` alone, the amplitude ``b_i`` of a sinusoid at its most effective frequency
    that brings some envelope variable of the linear closed loop at trim
    (:meth:`ClosedLoop.linear_closed_loop`, with ``u_bar`` from the interconnection) to the
    nearer of its bounds: ``b_i = min_j room_j / max_w |G_ji(e^{jw})|`` on a grid of ``n_freq``
    frequencies (log-spaced from 1e-4 rad/sample to pi, and 0). The default search box is
    :meth:`UASPair.box` scales these by ``1 / sqrt(k)`` for ``k`` searched channels.
    """
    cl, ic = loop.linear_closed_loop(), loop.linear_interconnection()
    n = cl.A.shape[0]
    C = np.vstack([cl.C, np.hstack([ic.D[:, :12], ic.C])])            # [x_bar; u_bar]
    D = np.vstack([cl.D, ic.D[:, 12:]])
    cols = uas_envelope_columns(envelope)
    trim = uas_absolute(loop, np.zeros(12), np.zeros(6), cols)
    room = np.minimum(envelope.upper - trim, trim - envelope.lower)
    peak = np.zeros((len(cols), cl.B.shape[1]))
    for w in np.concatenate([[0.0], np.logspace(-4.0, np.log10(np.pi), n_freq - 1)]):
        G = C[cols] @ np.linalg.solve(np.exp(1j * w) * np.eye(n) - cl.A, cl.B) + D[cols]
        peak = np.maximum(peak, np.abs(G))
    with np.errstate(divide="ignore"):
        return np.min(room[:, None] / peak, axis=0)            # inf: the channel has no effect


@functools.lru_cache(maxsize=16)
def _shared_loop(airspeed: float, dt: float, turbulence, compiled: bool):
    from lftgym.systems.uas.closed_loop import ClosedLoop
    return ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence, compiled=compiled)


def reference_loop(airspeed: float, dt: float, turbulence, compiled: bool = True):
    """The nonlinear closed loop, one per ``(airspeed, dt, turbulence, compiled)`` in a process, so
    that its compiled time loop (:class:`~lftgym.backend.Scan`) is built and compiled once for
    every pair."""
    from lftgym.systems.uas.closed_loop import ClosedLoop
    try:
        return _shared_loop(float(airspeed), float(dt), turbulence, use_compiled(compiled))
    except TypeError:                       # an unhashable turbulence description: not shared
        return ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence, compiled=compiled)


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


def uas_draw_noise(rng: np.random.Generator, horizon: int, loop) -> dict[str, np.ndarray]:
    """The physical turbulence (horizon, 3) and sensor noise (horizon, 12) of one run, in d's units."""
    from lftgym.systems.uas.closed_loop import physical_disturbance
    turbulence, sensor = physical_disturbance(rng, (horizon,), loop.dt)
    return {"turbulence": turbulence, "sensor": sensor}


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


def first_invalid(checks: Sequence[tuple[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The valid prefix of each row and why it ended.

    Parameters
    ----------
    checks : sequence of (reason, ok)
        ``ok`` (batch, steps) bool: where the sample passes that check; checked in this order.

    Returns
    -------
    valid : (batch, steps) bool
        True up to (excluding) the first sample that fails any check.
    reason : (batch,) str
        The first failing check's reason at that sample ("" where no sample failed).
    """
    ok = np.logical_and.reduce([c for _, c in checks])
    valid = np.logical_and.accumulate(ok, axis=1)
    first = np.argmin(valid, axis=1)                     # first False (0 if all True: masked below)
    rows = np.arange(ok.shape[0])
    reason = np.full(ok.shape[0], "", dtype=object)
    for name, c in reversed(checks):                      # the earliest check in the order wins
        reason = np.where(~c[rows, first], name, reason)
    return valid, np.where(valid[:, -1], "", reason)


class UASPair(ErrorPair):
    """The nonlinear UAS closed loop against a model closed loop, driven by the searched d.

    The reference is ``ClosedLoop()`` (nonlinear EOM, aerodynamics, propulsion, actuators). The
    model loop has the same controller, wind filters and sensors, and its EOM replaced by the
    discrete linearisation ``A_d x_bar + B_d u_bar`` (``model="linear"``, m = 0) or by a PolyLPV
    stepped quasi-LPV (``rho = scheduling(x_bar, u_bar)`` from the model's own state). ``kind``:

    - ``"iqc"``: the model loop is the system the IQC analysis sees: also the aerodynamics,
      propulsion, actuators (unsaturated) and wind rotation linearised at trim
      (``ClosedLoop(linear_subsystems=True)``). Its bound is the Delta_E the IQC uses, so that the
      nonlinear loop lies inside {LFT, Delta_E}.
    - ``"eom"``: both loops share the nonlinear subsystems; only the EOM differs (the PNLSS plus
      reduction error that the paper's Delta_E accounts for, Section VI-3).
    - ``"gain"``: no model; ``delta y`` is the reference's own ``x_bar`` (the nonlinear loop's
      gain from d to x_bar, the lower end of the sandwich).

    The output is ``x_bar`` (12) and ``d`` (18 channels, normalised; names
    :attr:`ClosedLoop.disturbance_names`) is the searched signal itself; channels not searched
    are 0; the default box is :meth:`box` (from :func:`edge_amplitudes`). Scenario:
    straight-and-level flight at trim. A sample is valid while the reference's
    envelope variables lie in ``envelope`` and, with ``scheduling_bounds``, the model's
    scheduling lies in them; both loops finite.

    Parameters
    ----------
    airspeed, dt, turbulence :
        As for :class:`lftgym.systems.uas.closed_loop.ClosedLoop` (``turbulence`` sets the
        Dryden filters' sigmas, so the physical scale of the turbulence channels).
    model : "linear" or PolyLPV
        The EOM model (a PolyLPV with nx = 12, nu = 6 acting on deviations).
    scheduling : callable, optional
        ``(x_bar, u_bar) -> rho``; default: the deviations named by the PolyLPV's parameters. A
        backend-generic map (:func:`~lftgym.backend.array_namespace`) is compiled with the
        model loop; a plain numpy one is called on the host from the compiled loop
        (:func:`~lftgym.backend.traceable`: slower, and it must be complex-step safe).
    scheduling_bounds : (lower, upper), optional
        Bounds of the model's scheduling vector (the SLTV ranges the IQC analysis is given).
    kind : {"iqc", "eom", "gain"}
    envelope : Envelope, optional
        The envelope H over absolute EOM states and inputs (default
        :func:`lftgym.systems.uas.default_envelope`); it must contain the trim point.
    compiled : bool
        Simulate both loops (and the adjoint, :mod:`lftgym.envs.uas_gradients`) compiled where
        JAX is available (the default), or as the numpy reference.
    """

    def __init__(self, *, airspeed: float = 25.0, dt: float = 0.02, turbulence="light",
                 model: str | PolyLPV = "linear", scheduling: Scheduling | None = None,
                 scheduling_bounds=None, kind: str = "iqc", envelope=None, compiled: bool = True) -> None:
        from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
        from lftgym.systems.uas.eom import INPUT_NAMES, STATE_NAMES
        if kind not in PAIR_KINDS:
            raise ConfigError(f"unknown UAS pair kind {kind!r}; use one of {PAIR_KINDS}")
        self.kind = kind
        self.reference = reference_loop(airspeed, dt, turbulence, compiled)
        self.envelope = uas_default_envelope() if envelope is None else envelope
        self._cols = uas_envelope_columns(self.envelope)
        at_trim = uas_absolute(self.reference, np.zeros(12), np.zeros(6), self._cols)
        if not self.envelope.contains(at_trim[None])[0]:
            outside = [n for n, v, lo, hi in zip(self.envelope.names, at_trim, self.envelope.lower,
                                                 self.envelope.upper) if not lo <= v <= hi]
            raise ConfigError(f"the envelope excludes the trim point in {outside}; widen it so that "
                              "it contains the operating point")
        self._rho = None
        self.model = None
        if kind != "gain":
            if isinstance(model, str):
                if model != "linear":
                    raise ConfigError(f"unknown model {model!r}; use 'linear' or a PolyLPV")
                step = linear_eom_step(airspeed, dt)
            elif isinstance(model, PolyLPV):
                if model.nx != 12 or model.nu != 6:
                    raise ShapeError(f"the PolyLPV must model the EOM (nx=12, nu=6), got nx={model.nx}, "
                                     f"nu={model.nu}")
                rho = scheduling or default_scheduling(model, STATE_NAMES + INPUT_NAMES)
                self._rho = rho
                compiled_rho = traceable(rho, "the scheduling map")
                step = lambda x, u: model.step(x, u, compiled_rho(x, u))[0]  # noqa: E731
            else:
                raise ConfigError(f"model must be 'linear' or a PolyLPV, got {type(model).__name__}")
            self.model = ClosedLoop(airspeed=airspeed, dt=dt, turbulence=turbulence, eom_step=step,
                                    linear_subsystems=kind == "iqc", compiled=compiled)
        self._bounds = None
        if scheduling_bounds is not None:
            lo, hi = (np.asarray(b, dtype=float) for b in scheduling_bounds)
            if self._rho is None:
                raise ConfigError("scheduling_bounds need a PolyLPV model (the linear model has no scheduling)")
            n_rho = np.shape(self._rho(np.zeros((1, 12)), np.zeros((1, 6))))[-1]
            if lo.shape != (n_rho,) or hi.shape != (n_rho,) or np.any(lo > hi):
                raise ConfigError(f"scheduling_bounds must be (lower, upper) with {n_rho} entries each (the "
                                  f"model's scheduling parameters) and lower <= upper, got {lo} and {hi}")
            self._bounds = (lo, hi)
        self.dt = self.reference.dt
        self.signal_names = self.reference.disturbance_names
        self.edge = edge_amplitudes(self.reference, self.envelope)
        self.default_bounds = self.box(self.live_channels)
        self.initial_values = dict.fromkeys(self.signal_names, 0.0)     # d ramps up from 0 (trim)
        self.default_interpolation = "linear"
        #: 12 segments of 5 s: 60 s, more than five times the linear loop's slowest time constant
        self.default_segmentation = (12, int(round(5.0 / self.dt)))
        self._trim_fpa = float(self.reference.trim.flight_path_angle)
        self._states = self._cols < 12
        self._half = np.maximum(0.5 * self.envelope.width, 1e-12)
        self.obs_dim = (1 if self.model is None else 2) * int(self._states.sum())

    @property
    def live_channels(self) -> tuple[str, ...]:
        """The disturbance channels that act on the loop (all but, e.g., turbulence 'none')."""
        return tuple(n for n, b in zip(self.signal_names, self.edge) if np.isfinite(b))

    def box(self, names) -> dict[str, tuple[float, float]]:
        """The default search box of the channels ``names``: ``|d_i| <= edge_i / sqrt(k)``.

        With ``k`` channels searched, a uniformly random input in the box has, to first order, a
        response of about the size of the edge of H (the channels' contributions add in
        quadrature), and inputs aligned on a few channels reach it.
        """
        names = list(names)
        edge = dict(zip(self.signal_names, self.edge))
        dead = [n for n in names if not np.isfinite(edge[n])]
        if dead:
            raise ConfigError(f"disturbance channel(s) {dead} have no effect on this loop (e.g. turbulence "
                              "'none'); leave them out of the searched signals")
        scale = 1.0 / np.sqrt(len(names))
        return {n: (-scale * edge[n], scale * edge[n]) for n in names}

    def initial(self, batch):
        state = {"ref": self.reference.initial_state(batch)}
        if self.model is not None:
            state["mod"] = self.model.initial_state(batch)
        return state

    def _run(self, loop, state, d, start: int):
        return loop.advance(dataclasses.replace(state, step=start), steps=d.shape[1], fpa=self._trim_fpa,
                            heading=0.0, steady_wind=d[:, :, :3], turbulence_noise=d[:, :, 3:6],
                            sensor_noise=d[:, :, 6:])

    def validity(self, xs, us, alive=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The valid prefix (batch, steps), why it ended (batch,) and whether the reference left H
        at any sample (batch,, information only), from the sampled ``x_bar`` and
        ``u_bar`` of the reference loop (``xs[0], us[0]``) and of the model loop (``xs[1], us[1]``,
        if any): both loops finite, within the divergence limits and, where ``alive`` (the loops'
        ``Segment.alive`` masks) is given, not yet diverged (a diverged loop's state is frozen);
        the reference inside H; the model's scheduling inside its bounds."""
        from lftgym.systems.uas.closed_loop import DIVERGENCE_LIMITS
        z = uas_absolute(self.reference, xs[0], us[0], self._cols)
        inside = np.all((z >= self.envelope.lower) & (z <= self.envelope.upper), axis=2)
        finite = np.logical_and.reduce([np.all(np.abs(x) < DIVERGENCE_LIMITS, axis=2) for x in xs])
        if alive is not None:
            finite &= np.logical_and.reduce(list(alive))
        checks = [("diverged", finite), ("left_envelope", inside)]
        if self._bounds is not None:
            rho = self._rho(xs[1], us[1])
            checks.append(("scheduling", np.all((rho >= self._bounds[0]) & (rho <= self._bounds[1]), axis=2)))
        valid, reason = first_invalid(checks)
        return valid, reason, ~inside.all(axis=1)

    def advance(self, state, signals, start, noise):
        ref_state, ref_seg = self._run(self.reference, state["ref"], signals, start)
        new_state, dy, diverged = {"ref": ref_state}, ref_seg.x_bar, ref_seg.diverged
        xs, us, alive = [ref_seg.x_bar], [ref_seg.u_bar], [ref_seg.alive]
        if self.model is not None:
            mod_state, mod_seg = self._run(self.model, state["mod"], signals, start)
            new_state["mod"], dy = mod_state, ref_seg.x_bar - mod_seg.x_bar
            diverged = diverged | mod_seg.diverged
            xs.append(mod_seg.x_bar)
            us.append(mod_seg.u_bar)
            alive.append(mod_seg.alive)
        valid, reason, left = self.validity(xs, us, alive)
        return new_state, PairSegment(dy, signals, diverged & valid[:, -1], left, valid, reason)

    def observe(self, state):
        cols, trim = self._cols[self._states], self.reference.trim.x
        center, half = self.envelope.center[self._states], self._half[self._states]
        loops = [state["ref"]] + ([state["mod"]] if self.model is not None else [])
        return np.concatenate([(s.x_bar[:, cols] + trim[cols] - center) / half for s in loops], axis=1)
