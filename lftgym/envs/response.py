"""A member-independent observation for falsification policies: the response so far.

The ErrorGain env observes the states of both simulated systems (in each pair's own coordinates)
and ``log1p`` of the running norms (in the pair's units): right for a policy trained on one pair,
meaningless for a policy that is to serve a family of pairs. :class:`ResponseView` is the ErrorGain
env of the same pair (the same simulation, objective and parameters) observed through what any
pair shows alike, its response so far:

- for each of the last ``window`` segments (default: all ``n_segments`` of the run; most recent
  first, zeros before the run started): the
  searched signals' last sample, normalised to [-1, 1] by their bounds (the agent's own inputs);
  the error output's mean over the segment and its last sample, divided by the RMS of the error
  output over the run so far (so a member's gain scale drops out); and the segment's own ratio
  ``||delta y_j|| / ||d_j||`` divided by the run's ratio so far (whether the segment did better or
  worse than the run: the direction a policy should steer);
- the time fraction (segment index over ``n_segments``), as every falsification env.

Its shape depends on the numbers of searched signals and error outputs only, its scale on none of
the pair's: one policy can serve random LTI pairs of given sizes, small nonlinear systems with
random parameters, or the UAS pairs over m.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from lftgym._checks import check_integer
from lftgym.envs.base import OBS_CLIP
from lftgym.envs.error_gain import ErrorGain
from lftgym.envs.pairs import ErrorPair
from lftgym.errors import ConfigError

__all__ = ["ResponsePair", "ResponseView", "response_dim"]


def response_dim(n_signals: int, n_outputs: int, window: int) -> int:
    """Entries of the response part of the observation (without the time fraction)."""
    return window * (n_signals + 2 * n_outputs + 1)


class ResponsePair(ErrorPair):
    """A pair that also keeps, per row, the last ``window`` segments' input and error output.

    Its state is ``{"inner": the pair's state, "history": (batch, window, n_signals + 2 ny + 2),
    "error_sq", "input_sq", "samples": (batch,)}``; :meth:`observe` turns it into the response
    features of the module docstring. The simulation is the inner pair's, untouched.

    Parameters
    ----------
    pair : ErrorPair
        The pair simulated.
    n_outputs : int
        Error outputs of the pair (the last axis of its ``dy``).

    The searched signals, their bounds and the window are set by :meth:`bind` (the env knows them).
    """

    def __init__(self, pair: ErrorPair, *, n_outputs: int) -> None:
        self.inner = pair
        self.n_outputs = int(n_outputs)
        self.obs_dim = 0
        for name in ("signal_names", "default_bounds", "dt", "initial_values", "constant_signals",
                     "default_interpolation"):
            setattr(self, name, getattr(pair, name))
        if hasattr(pair, "default_segmentation"):
            self.default_segmentation = pair.default_segmentation
        self._columns: np.ndarray | None = None

    def bind(self, columns: np.ndarray, lower: np.ndarray, upper: np.ndarray, window: int) -> None:
        """The searched signals (their columns among the pair's signals), their bounds, and the
        segments of history observed."""
        self.window = check_integer(window, "window", low=1)
        self._columns = np.asarray(columns, dtype=int)
        self._center, self._half = 0.5 * (upper + lower), np.maximum(0.5 * (upper - lower), 1e-300)
        self.obs_dim = response_dim(self._columns.size, self.n_outputs, self.window)

    def draw_noise(self, rng, horizon):
        return self.inner.draw_noise(rng, horizon)

    def initial(self, batch):
        width = self._columns.size + 2 * self.n_outputs + 2
        return {"inner": self.inner.initial(batch), "history": np.zeros((batch, self.window, width)),
                "error_sq": np.zeros(batch), "input_sq": np.zeros(batch), "samples": np.zeros(batch)}

    def advance(self, state, signals, start, noise):
        inner, seg = self.inner.advance(state["inner"], signals, start, noise)
        valid = np.ones(seg.dy.shape[:2], dtype=bool) if seg.valid is None else seg.valid
        keep = valid[:, :, None]
        dy, d = np.where(keep, seg.dy, 0.0), np.where(keep, seg.d, 0.0)
        counted = np.maximum(valid.sum(axis=1), 1)
        last = np.clip(counted - 1, 0, None)
        rows = np.arange(dy.shape[0])
        inputs = (signals[rows, last][:, self._columns] - self._center) / self._half
        error_sq, input_sq = np.sum(dy ** 2, axis=(1, 2)), np.sum(d ** 2, axis=(1, 2))
        entry = np.concatenate([inputs, dy.sum(axis=1) / counted[:, None], dy[rows, last],
                                error_sq[:, None], input_sq[:, None]], axis=1)
        history = np.concatenate([entry[:, None], state["history"][:, :-1]], axis=1)
        return ({"inner": inner, "history": history, "error_sq": state["error_sq"] + error_sq,
                 "input_sq": state["input_sq"] + input_sq,
                 "samples": state["samples"] + valid.sum(axis=1)}, seg)

    def observe(self, state):
        history = state["history"]
        ns, ny = self._columns.size, self.n_outputs
        with np.errstate(all="ignore"):
            rms = np.sqrt(state["error_sq"] / np.maximum(state["samples"], 1.0))
            scale = np.where(rms > 0, 1.0 / np.where(rms > 0, rms, 1.0), 0.0)[:, None, None]
            outputs = history[:, :, ns:ns + 2 * ny] * scale
            ratio = np.sqrt(state["error_sq"] / state["input_sq"])
            segment = np.sqrt(history[:, :, -2] / history[:, :, -1])
            relative = np.where(np.isfinite(segment) & (ratio[:, None] > 0),
                                segment / np.where(ratio > 0, ratio, 1.0)[:, None], 0.0)
        features = np.concatenate([history[:, :, :ns], outputs, relative[:, :, None]], axis=2)
        return np.nan_to_num(features, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP).reshape(
            history.shape[0], -1)


class ResponseView(ErrorGain):
    """The ErrorGain env of ``pair`` observed through its response so far (module docstring).

    ``evaluate``, the rewards, the final info and the objective are those of
    ``ErrorGain(pair=pair, ...)`` with the same settings; only the observation differs:
    ``Box(float32)`` of the response features (clipped to [-10, 10]) and the time fraction.

    Parameters
    ----------
    pair : ErrorPair
        The pair to simulate.
    window : int, optional
        Segments of history in the observation; default ``n_segments`` (the whole run).
    n_outputs : int, optional
        The pair's error outputs; default: found by simulating one sample of one row.
    **settings
        ErrorGain's settings (``n_segments``, ``segment_steps``, ``signals``, ``points``,
        ``interpolation``, ``noise_seed``).
    """

    def __init__(self, *, pair: ErrorPair, window: int | None = None, n_outputs: int | None = None,
                 **settings) -> None:
        if not isinstance(pair, ErrorPair):
            raise ConfigError(f"ResponseView needs an ErrorPair object, got {type(pair).__name__}")
        if n_outputs is None:
            n_outputs = pair.advance(pair.initial(1), np.zeros((1, 1, len(pair.signal_names))), 0,
                                     pair.draw_noise(np.random.default_rng(0), 1))[1].dy.shape[-1]
        wrapped = ResponsePair(pair, n_outputs=n_outputs)
        super().__init__(pair=wrapped, **settings)
        wrapped.bind(self._columns, self.signals.lower, self.signals.upper,
                     self.n_segments if window is None else window)
        self.window = wrapped.window
        dim = wrapped.obs_dim + 1
        low = np.concatenate([np.full(wrapped.obs_dim, -OBS_CLIP), [0.0]]).astype(np.float32)
        self.observation_space = spaces.Box(low, np.full(dim, OBS_CLIP, np.float32), (dim,), np.float32)

    @classmethod
    def of(cls, env, window: int | None = None) -> ResponseView:
        """The view of an existing ErrorGain env (possibly wrapped): its pair, signals, bounds,
        segments, control points, interpolation and noise seed."""
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, ErrorGain):
            raise ConfigError(f"a response view needs an ErrorGain env, got {type(base).__name__}")
        pair = base.pair.inner if isinstance(base.pair, ResponsePair) else base.pair
        sig = base.signals
        return cls(pair=pair, window=window, n_segments=base.n_segments,
                   segment_steps=sig.segment_steps, signals={s.name: (s.lower, s.upper) for s in sig.signals},
                   points=sig.points, interpolation=sig.interpolation, noise_seed=base.noise_seed)

    def _norm_features(self, sums, batch):
        return np.zeros((batch, 0))             # the response features replace the running norms
