"""The ErrorGain environment: falsify the l2 gain of a reference-minus-model error system (eq. (14))."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lftgym._checks import as_finite_array, check_choice, check_integer, check_keywords, check_seed
from lftgym.envelope import Envelope
from lftgym.envs.base import FalsificationEnv, SegmentResult
from lftgym.envs.pairs import ErrorPair, LTIPair, SmallSystemPair
from lftgym.envs.uas_pair import UASPair
from lftgym.envs.signals import INTERPOLATIONS, SignalSet
from lftgym.errors import ConfigError
from lftgym.systems import small

#: below this input energy the ratio is reported as 0 (no input has entered yet)
MIN_INPUT_ENERGY = 1e-300


#: the pair kinds of :func:`make_pair`
PAIRS = ("uas", "lti", "small")


def make_pair(pair: str | ErrorPair, **kwargs) -> ErrorPair:
    """Build a pair from its kind and keyword arguments (see :class:`ErrorGain`).

    Unknown keywords and an envelope that is not an :class:`~lftgym.envelope.Envelope` raise
    :class:`ConfigError` here, before the pair is built.
    """
    if isinstance(pair, ErrorPair):
        if kwargs:
            raise ConfigError(f"options {sorted(kwargs)} apply to a pair kind, not to a pair object")
        return pair
    if not isinstance(pair, str) or pair not in PAIRS:
        raise ConfigError(f"unknown pair {pair!r:.40}; use 'uas', 'lti', 'small' or an ErrorPair")
    if kwargs.get("scheduling_bounds") is not None:
        bounds = kwargs["scheduling_bounds"]
        if isinstance(bounds, (str, bytes)) or not hasattr(bounds, "__len__") or len(bounds) != 2:
            raise ConfigError(f"scheduling_bounds must be a (lower, upper) pair of arrays, got {bounds!r:.40}")
        kwargs["scheduling_bounds"] = tuple(as_finite_array(b, f"scheduling_bounds[{i}]", ndim=1)
                                            for i, b in enumerate(bounds))
    envelope = kwargs.get("envelope")
    if envelope is not None and not isinstance(envelope, Envelope):
        raise ConfigError(f"envelope must be an lftgym.Envelope (or None for the default), got "
                          f"{type(envelope).__name__} {envelope!r:.40}")
    if pair == "lti":
        if "reference" not in kwargs or "model" not in kwargs:
            raise ConfigError("pair='lti' needs reference=(A, B, C, D) and model=(A, B, C, D)")
        check_keywords(LTIPair, kwargs, "the 'lti' pair")
        return LTIPair(kwargs.pop("reference"), kwargs.pop("model"), **kwargs)
    if pair == "small":
        system = kwargs.pop("system", "pendulum")
        if isinstance(system, str):
            makers = {"pendulum": small.pendulum, "duffing": small.duffing, "academic": small.academic}
            if system not in makers:
                raise ConfigError(f"unknown small system {system!r}; use one of {sorted(makers)}")
            system = makers[system]()
        check_keywords(SmallSystemPair, kwargs, "the 'small' pair")
        return SmallSystemPair(system, **kwargs)
    check_keywords(UASPair, kwargs, "the 'uas' pair")
    return UASPair(**kwargs)


class ErrorGain(FalsificationEnv):
    """Falsification of the l2-induced norm of the error between a reference and a model.

    ## Description

    A reference system and a model system start from zero deviation and are driven by the same
    disturbance ``d`` over ``n_segments * segment_steps`` samples; the objective (to maximise) is
    the paper's eq. (14) ratio ``||delta y||_l2 / ||d||_l2`` over the horizon, where
    ``delta y = y_reference - y_model``. Any lower bound found this way bounds the dynamic
    uncertainty Delta_E from below (Section V-A).

    Pairs (``pair``):

    - ``"uas"`` (default): the nonlinear UAS closed loop against a model closed loop
      (:class:`lftgym.envs.uas_pair.UASPair`; ``kind="iqc"``: the loop the IQC analysis sees,
      ``"eom"``: only the EOM differs, ``"gain"``: the nonlinear loop's own d -> x_bar gain);
      ``y = x_bar``. Searched by default: every channel of the normalised disturbance ``d``
      (wind, turbulence, sensor noise; 18 channels) as piecewise-linear signals from 0 with one
      control point per segment, over straight-and-level flight at trim. A run counts up to its
      last sample inside the envelope H (and the model's scheduling bounds); see Episode End.
    - ``"lti"``: two discrete LTI systems (``reference``, ``model``); ``d`` is the searched signal
      (one bounded value per channel and segment); an exact answer exists
      (:func:`lftgym.envs.exact_gain`).
    - ``"small"``: a small nonlinear system (``system="pendulum" | "duffing" | "academic"`` or a
      SmallSystem) against ``model="linear"`` or a PolyLPV (``scheduling`` optional); ``d`` is the
      input deviation.
    - an :class:`lftgym.envs.pairs.ErrorPair` instance.

    ## Action Space

    ``Box(-1, 1, (n_signals * points,), float32)``: the next segment's control points, mapped
    affinely onto each searched signal's bounds.

    ## Observation Space

    ``Box(float32)``: the normalised states of both systems (clipped to [-10, 10]), the time
    fraction, and ``log1p`` of the running norms ``||delta y||`` and ``||d||``.

    ## Rewards

    The increase of the running ratio over the step; the rewards of an episode sum to the objective.

    ## Episode End

    Terminates after ``n_segments`` steps, or early when a system diverges (non-finite values or
    states beyond the pair's bound; a diverged run keeps the ratio of its last finite segment), or
    when the run stops being a valid witness (UAS: it left H, or the model's scheduling left its
    bounds): the ratio is then that of the valid prefix and ``info["invalid"]`` says why.
    Never truncates.

    ## Arguments

    - ``pair``: see above; further keyword arguments go to the pair (``reference``, ``model``,
      ``system``, ``scheduling``, ``dt``, ``substeps``, ``airspeed``, ``turbulence``, ...).
    - ``n_segments``, ``segment_steps``: decision steps and samples per step; default the pair's
      ``default_segmentation`` (UAS: 12 segments of 5 s, a 60 s horizon, more than five times the
      linear loop's slowest time constant of 10 s; other pairs: 10 of 25 samples).
    - ``signals``: mapping name -> (lower, upper) of the searched signals (default: the pair's).
    - ``points`` (1), ``interpolation`` ("hold" or "linear"; default: "linear" for the UAS,
      "hold" otherwise): the parametrisation per segment.
    - ``noise_seed`` (0): seed of the unsearched randomness (``reset(seed=...)`` replaces it).
    """

    def __init__(self, *, pair: str | ErrorPair = "uas", n_segments: int | None = None,
                 segment_steps: int | None = None,
                 signals: Mapping[str, Sequence[float]] | None = None, points: int = 1,
                 interpolation: str | None = None, noise_seed: int | None = 0, **pair_kwargs) -> None:
        # the env's own settings first: they are cheap to check, the UAS pair is not to build
        for name, value in (("n_segments", n_segments), ("segment_steps", segment_steps)):
            if value is not None:
                check_integer(value, name, low=1)
        check_integer(points, "points", low=1)
        check_seed(noise_seed, "noise_seed")
        if interpolation is not None:
            check_choice(interpolation, "interpolation", INTERPOLATIONS)
        self.pair = make_pair(pair, **pair_kwargs)
        default_segments, default_steps = getattr(self.pair, "default_segmentation", (10, 25))
        n_segments = default_segments if n_segments is None else n_segments
        segment_steps = default_steps if segment_steps is None else segment_steps
        bounds = self.pair.default_bounds if signals is None else signals
        signal_set = SignalSet.from_bounds(bounds, allowed=self.pair.signal_names,
                                           initial=self.pair.initial_values,
                                           constant=self.pair.constant_signals,
                                           segment_steps=segment_steps, points=points,
                                           interpolation=interpolation or self.pair.default_interpolation)
        self._columns = [self.pair.signal_names.index(n) for n in signal_set.names]
        super().__init__(signals=signal_set, n_segments=n_segments, obs_state_dim=self.pair.obs_dim,
                         n_norms=2, noise_seed=noise_seed)

    def full_signals(self, values: np.ndarray) -> np.ndarray:
        """All of the pair's signals from the searched ones (unsearched ones held at 0)."""
        full = np.zeros(values.shape[:-1] + (len(self.pair.signal_names),))
        full[..., self._columns] = values
        return full

    def _draw_noise(self, rng):
        return self.pair.draw_noise(rng, self.horizon)

    def _initial(self, batch):
        return self.pair.initial(batch)

    def _advance(self, state, values, segment, noise):
        state, seg = self.pair.advance(state, self.full_signals(values), segment * self.segment_steps,
                                       noise)
        if seg.valid is None:
            sums = {"error_sq": np.sum(seg.dy ** 2, axis=(1, 2)), "input_sq": np.sum(seg.d ** 2, axis=(1, 2))}
            return state, SegmentResult(sums, seg.diverged, seg.left_envelope)
        keep = seg.valid[:, :, None]                 # the valid prefix only (module docstring of base)
        sums = {"error_sq": np.sum(np.where(keep, seg.dy, 0.0) ** 2, axis=(1, 2)),
                "input_sq": np.sum(np.where(keep, seg.d, 0.0) ** 2, axis=(1, 2))}
        return state, SegmentResult(sums, seg.diverged, seg.left_envelope, ended=~seg.valid[:, -1],
                                    reason=seg.reason)

    def _objective(self, sums):
        error = np.sqrt(sums["error_sq"])
        inputs = np.sqrt(sums["input_sq"])
        ratio = np.where(sums["input_sq"] > MIN_INPUT_ENERGY, error / np.where(inputs > 0, inputs, 1.0), 0.0)
        return ratio, {"error_norm": error, "input_norm": inputs}

    def _observe_state(self, state):
        return self.pair.observe(state)

    def _norm_features(self, sums, batch):
        if not sums:
            return np.zeros((batch, 2))
        return np.log1p(np.sqrt(np.stack([sums["error_sq"], sums["input_sq"]], axis=1)))


def lti_error_gain(reference, model, n_segments: int, segment_steps: int) -> ErrorGain:
    """The ErrorGain environment of two discrete LTI systems (the benchmark with an exact answer).

    Parameters
    ----------
    reference, model : (A, B, C, D) tuples of discrete-time matrices, or discrete StateSpace
        Equal input and output sizes.
    n_segments, segment_steps : int
        The searched disturbance has one value per input channel and segment, in [-1, 1], held over
        the segment's ``segment_steps`` samples; the horizon is ``n_segments * segment_steps``
        samples from zero state, and both l2 norms of eq. (14) are taken over those samples.
    """
    return ErrorGain(pair=LTIPair(reference, model), n_segments=n_segments, segment_steps=segment_steps)
