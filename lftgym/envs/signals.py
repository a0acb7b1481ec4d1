"""The searched signals of a falsification environment: names, bounds and their parametrisation.

A falsification episode is split into ``n_segments`` segments of ``segment_steps`` samples. Each
searched signal gets ``points`` control points per segment; an agent chooses them in [-1, 1] and
they are mapped affinely onto the signal's bounds. Between control points a signal is either held
(piecewise constant) or linearly interpolated. Interpolation is causal: the samples of segment k
depend on the control points of segments 0..k only (segment k ramps from the last control point
of segment k - 1, or from the signal's ``initial`` value, to its own points), so an agent that
chooses segment by segment sees the same signal as a black-box search over the flat vector.
A signal may be a run constant (an initial condition, a steady wind): the first action's first
control point sets it for the whole run, and its other entries have no effect (they are left out
of the flat parameter vector, :meth:`SignalSet.live_entries`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lftgym._checks import check_choice, check_integer, check_number
from lftgym.errors import ConfigError

INTERPOLATIONS = ("hold", "linear")


@dataclass(frozen=True)
class Signal:
    """One searched signal.

    Parameters
    ----------
    name : str
        Its name (one of the names the simulated system accepts).
    lower, upper : float
        Bounds; the action value -1 maps to ``lower`` and +1 to ``upper``.
    initial : float, optional
        Start value of a linearly interpolated signal (the first segment ramps from it);
        ``None`` starts at the first control point. Ignored for held signals.
    constant : bool
        A run constant (an initial condition, a steady wind): set by the first action's first
        control point and held over the whole run; its entries in later actions have no effect.
    """

    name: str
    lower: float
    upper: float
    initial: float | None = None
    constant: bool = False

    def __post_init__(self) -> None:
        lo = check_number(self.lower, f"the lower bound of signal {self.name!r}")
        hi = check_number(self.upper, f"the upper bound of signal {self.name!r}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if lo > hi:
            raise ConfigError(f"signal {self.name!r}: lower bound {lo} exceeds upper bound {hi}; "
                              "pass (lower, upper) with lower <= upper")
        if self.initial is not None and not lo <= check_number(self.initial, f"the initial value of "
                                                               f"signal {self.name!r}") <= hi:
            raise ConfigError(f"signal {self.name!r}: initial value {self.initial} lies outside "
                              f"its bounds [{lo}, {hi}]")


class SignalSet:
    """The searched signals of an environment and the map from actions to sampled signal values.

    Parameters
    ----------
    signals : sequence of Signal
        The searched signals, in the order of the action vector's blocks.
    segment_steps : int
        Samples per segment.
    points : int
        Control points per signal and segment (``segment_steps`` must be a multiple of it).
    interpolation : {"hold", "linear"}
        Piecewise-constant or (causal) linear interpolation between control points.

    Notes
    -----
    An action has ``action_dim = len(signals) * points`` entries, ordered signal-major:
    ``[s0_p0, s0_p1, ..., s1_p0, ...]``.
    """

    def __init__(self, signals: Sequence[Signal], *, segment_steps: int, points: int = 1,
                 interpolation: str = "hold") -> None:
        self.signals = tuple(signals)
        if not self.signals:
            raise ConfigError("at least one searched signal is needed")
        names = [s.name for s in self.signals]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate signal names in {names}")
        check_choice(interpolation, "interpolation", INTERPOLATIONS)
        self.segment_steps = check_integer(segment_steps, "segment_steps", low=1)
        self.points = check_integer(points, "points", low=1)
        if self.segment_steps % self.points:
            raise ConfigError(f"segment_steps ({segment_steps}) must be a positive multiple of the "
                              f"number of control points per segment ({points})")
        self.interpolation = interpolation
        self.lower = np.array([s.lower for s in self.signals], dtype=float)
        self.upper = np.array([s.upper for s in self.signals], dtype=float)
        self._initial = np.array([np.nan if s.initial is None else s.initial for s in self.signals])
        self.constant = np.array([s.constant for s in self.signals], dtype=bool)

    @classmethod
    def from_bounds(cls, bounds: Mapping[str, Sequence[float]], *, allowed: Sequence[str],
                    initial: Mapping[str, float] | None = None, constant: Sequence[str] = (),
                    **kwargs) -> SignalSet:
        """Build from a mapping name -> (lower, upper), checking the names against ``allowed``;
        ``initial`` gives start values and ``constant`` the names of run constants."""
        if not isinstance(bounds, Mapping):
            raise ConfigError(f"signals must be a mapping name -> (lower, upper) of the signals "
                              f"{list(allowed)}, got {type(bounds).__name__} {bounds!r:.60}")
        unknown = [n for n in bounds if n not in allowed]
        if unknown:
            raise ConfigError(f"unknown signal name(s) {unknown}; this environment accepts "
                              f"{list(allowed)}")
        initial = dict(initial or {})
        signals = []
        for name, pair in bounds.items():
            if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence | np.ndarray) or len(pair) != 2:
                raise ConfigError(f"bounds of signal {name!r} must be a (lower, upper) pair, got {pair!r}")
            signals.append(Signal(name, pair[0], pair[1], initial.get(name), name in constant))
        return cls(signals, **kwargs)

    @property
    def names(self) -> tuple[str, ...]:
        """Signal names, in order."""
        return tuple(s.name for s in self.signals)

    @property
    def n_signals(self) -> int:
        """Number of searched signals."""
        return len(self.signals)

    @property
    def action_dim(self) -> int:
        """Entries of one action: signals x control points per segment."""
        return self.n_signals * self.points

    def live_entries(self, n_segments: int) -> np.ndarray:
        """Which entries of ``n_segments`` concatenated actions have an effect (bool, flat).

        All of them but the run constants' entries after their first control point of the first
        action: a run constant appears once in a flat parameter vector.
        """
        per_signal = np.ones((n_segments, self.n_signals, self.points), dtype=bool)
        per_signal[:, self.constant, :] = False
        per_signal[0, self.constant, 0] = True
        return per_signal.reshape(-1)

    def control_points(self, actions: np.ndarray) -> np.ndarray:
        """Map actions in [-1, 1] (clipped) to control points, shape (batch, n_signals, points)."""
        a = np.clip(np.asarray(actions, dtype=float), -1.0, 1.0)
        a = a.reshape(a.shape[0], self.n_signals, self.points)
        center, half = 0.5 * (self.upper + self.lower), 0.5 * (self.upper - self.lower)
        return center[:, None] + half[:, None] * a

    def hold_constants(self, points: np.ndarray, first: np.ndarray) -> np.ndarray:
        """``points`` with the run constants replaced by their value ``first`` (batch, n_signals)."""
        if not self.constant.any():
            return points
        return np.where(self.constant[None, :, None], first[:, :, None], points)

    def start_values(self, points: np.ndarray) -> np.ndarray:
        """Value each signal starts from in the first segment, shape (batch, n_signals)."""
        first = points[:, :, 0]
        return np.where(np.isnan(self._initial) | self.constant, first, self._initial)

    def segment_from_actions(self, actions: np.ndarray, first: np.ndarray | None = None,
                             previous: np.ndarray | None = None
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One segment's samples from its actions (the first segment when ``first`` is None).

        ``first`` holds the run constants' values (batch, n_signals) and ``previous`` the last
        control points of the previous segment. Returns ``(values, first, last)``: the samples
        (batch, segment_steps, n_signals), ``first`` (set from these actions in the first
        segment) and this segment's last control points, the ``previous`` of the next one.
        """
        points = self.control_points(actions)
        first = points[:, :, 0] if first is None else first
        points = self.hold_constants(points, first)
        previous = self.start_values(points) if previous is None else previous
        return self.segment(points, previous), first, points[:, :, -1]

    def segment(self, points: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Sampled values over one segment.

        Parameters
        ----------
        points : array, shape (batch, n_signals, points)
            This segment's control points (from :meth:`control_points`).
        previous : array, shape (batch, n_signals)
            Last control point of the previous segment (or :meth:`start_values`); used by
            linear interpolation only.

        Returns
        -------
        array, shape (batch, segment_steps, n_signals)
        """
        steps, p = self.segment_steps, self.points
        if self.interpolation == "hold":
            return np.repeat(points, steps // p, axis=2).transpose(0, 2, 1)
        # knots at 0 (previous value) and (j + 1) * steps / p; sample i lies at time i
        knots = np.concatenate([previous[:, :, None], points], axis=2)
        t = np.arange(steps) * (p / steps)          # in units of the knot spacing
        j = np.minimum(np.floor(t).astype(int), p - 1)
        frac = t - j
        values = knots[:, :, j] * (1.0 - frac) + knots[:, :, j + 1] * frac
        return values.transpose(0, 2, 1)

    # ---- transposes (vector-Jacobian products) of the parametrisation -----------------------
    def interpolation_weights(self) -> np.ndarray:
        """The matrix ``W`` (segment_steps, points + 1) of :meth:`segment`: sample ``i`` of a
        signal is ``W[i] @ [previous, points...]`` (column 0 weighs the previous segment's last
        control point; it is zero for held signals)."""
        steps, p = self.segment_steps, self.points
        W = np.zeros((steps, p + 1))
        if self.interpolation == "hold":
            W[np.arange(steps), 1 + np.arange(steps) // (steps // p)] = 1.0
            return W
        t = np.arange(steps) * (p / steps)
        j = np.minimum(np.floor(t).astype(int), p - 1)
        frac = t - j
        W[np.arange(steps), j] = 1.0 - frac
        W[np.arange(steps), j + 1] += frac
        return W

    def segment_from_actions_transpose(self, actions: np.ndarray, cot_values: np.ndarray,
                                       cot_last: np.ndarray, cot_first: np.ndarray, *,
                                       first_segment: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The transpose of :meth:`segment_from_actions` (reverse mode, one segment).

        Parameters
        ----------
        actions : array (batch, action_dim)
            The segment's actions (where the clipping is differentiated: its derivative is 1 for
            ``|a| <= 1`` and 0 outside, so a projected ascent sees the interior slope on the bound).
        cot_values : array (batch, segment_steps, n_signals)
            Cotangent of the segment's samples.
        cot_last : array (batch, n_signals)
            Cotangent of the returned last control points (the next segment's ``previous``).
        cot_first : array (batch, n_signals)
            Cotangent of the run constants' values accumulated from the later segments.
        first_segment : bool
            Whether this is segment 0 (where ``first`` and the start values are set).

        Returns
        -------
        cot_actions : array (batch, action_dim)
        cot_previous : array (batch, n_signals)
            Cotangent of ``previous`` (zero for the first segment, whose start values it absorbs).
        cot_first : array (batch, n_signals)
            ``cot_first`` plus this segment's contribution through :meth:`hold_constants`.
        """
        knots = np.einsum("bis,ik->bsk", cot_values, self.interpolation_weights())
        cot_points, cot_previous = knots[:, :, 1:].copy(), knots[:, :, 0]
        cot_points[:, :, -1] += cot_last
        if first_segment:     # transpose of start_values: the first control point or a constant
            starts = np.isnan(self._initial) | self.constant
            cot_points[:, :, 0] += np.where(starts, cot_previous, 0.0)
            cot_previous = np.zeros_like(cot_previous)
        cot_first = cot_first + np.where(self.constant, cot_points.sum(axis=2), 0.0)
        cot_points = np.where(self.constant[None, :, None], 0.0, cot_points)
        if first_segment:     # transpose of first = points[:, :, 0]
            cot_points[:, :, 0] += cot_first
        a = np.asarray(actions, dtype=float).reshape(cot_points.shape)
        half = 0.5 * (self.upper - self.lower)
        cot_actions = np.where(np.abs(a) <= 1.0, half[:, None] * cot_points, 0.0)
        return cot_actions.reshape(a.shape[0], -1), cot_previous, cot_first
