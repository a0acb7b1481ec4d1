"""The default envelope H of the UAS case study, and the flights it was derived from.

:func:`default_envelope` bounds the EOM states ``p, q, r, u, v, w, phi, theta`` (absolute
values), ``psi`` (relative to the path, below; the positions do not enter ``f``) and the EOM inputs ``Fx, Fy, Fz, Mx, My, Mz``. It is as wide
as the closed loop reaches in the default scenarios, plus a margin: :func:`derive_envelope` flies
the batch :func:`default_scenarios` (72 flights of 60 s: light and moderate turbulence; flight-path
angle ramped from 0 to -10, 0 or +10 deg over 0-12 s, held to 36 s and ramped back to 0 by 48 s;
heading ramped from 0 to -90, 0 or +90 deg over 12-24 s; four seeds per case, each with its own
horizontal steady wind of up to :data:`MAX_STEADY_WIND` m/s in a random direction), takes the
range ``[min, max]`` of every variable over all samples, widens it by :data:`MARGIN` of its
width on both sides and rounds outward to two significant digits.

The heading is bounded relative to the path, ``wrap(psi - psi_ref)`` (the state of
:func:`lftgym.systems.uas.reference.relative_state`, whose docstring derives why the EOM need no
more): the flights turn through 90 deg, which no model scheduled on the absolute heading should
have to cover.

The hard-coded bounds below are the output of ``python -m lftgym.systems.uas.envelope``
(default controller: the Riccati H-infinity design of :mod:`lftgym.control.riccati`;
``dt = 0.02``, seed 0, 72 flights, none diverged); that command re-derives and prints them.
Ranges seen -> bounds (rates rad/s, velocities m/s, angles rad, N, N m)::

    p      [-0.981,  1.045]  -> [-1.2,  1.3]     Fx  [ -31.6,  54.1]   -> [ -41,   63]
    q      [-0.637,  0.554]  -> [-0.76, 0.68]    Fy  [ -25.9,  24.5]   -> [ -31,   30]
    r      [-0.323,  0.299]  -> [-0.39, 0.37]    Fz  [-224.4,  -4.21]  -> [-250,   18]
    u      [20.61,  26.68]   -> [20,    28]      Mx  [ -12.8,  12.1]   -> [ -16,   15]
    v      [-8.02,   8.98]   -> [-9.8,  11]      My  [  -7.88,  7.43]  -> [-9.5,  9.0]
    w      [-3.87,   7.43]   -> [-5.1,  8.6]     Mz  [  -5.25,  5.47]  -> [-6.4,  6.6]
    phi    [-0.530,  0.530]  -> [-0.64, 0.64]
    theta  [-0.313,  0.437]  -> [-0.39, 0.52]
    psi    [-0.330,  0.288]  -> [-0.4,  0.36]    (relative to the path)

The widest ranges come from moderate turbulence (gusts of 4-5 m/s change the angle of attack by
about 10 deg, hence Fz from nearly 0 to twice the weight) and from steady wind (crab angles, the
heading relative to the path, of up to asin(3 / 25) = 6.9 deg in a 3 m/s cross wind, on top of the lag behind the
heading ramps; along-track speed corrections in u).
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from lftgym.envelope import Envelope
from lftgym.systems.uas.closed_loop import ClosedLoop
from lftgym.systems.uas.eom import INPUT_NAMES, STATE_NAMES
from lftgym.systems.uas.reference import relative_state

#: Variables of the default envelope: the EOM states without the positions, and the EOM inputs.
ENVELOPE_NAMES = STATE_NAMES[:9] + INPUT_NAMES
MAX_FPA_DEG = 10.0
MAX_HEADING_CHANGE_DEG = 90.0
MAX_STEADY_WIND = 3.0
MARGIN = 0.1

#: Output of ``python -m lftgym.systems.uas.envelope`` (see the module docstring).
_DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "p": (-1.2, 1.3), "q": (-0.76, 0.68), "r": (-0.39, 0.37),
    "u": (20.0, 28.0), "v": (-9.8, 11.0), "w": (-5.1, 8.6),
    "phi": (-0.64, 0.64), "theta": (-0.39, 0.52), "psi": (-0.4, 0.36),
    "Fx": (-41.0, 63.0), "Fy": (-31.0, 30.0), "Fz": (-250.0, 18.0),
    "Mx": (-16.0, 15.0), "My": (-9.5, 9.0), "Mz": (-6.4, 6.6),
}


def default_envelope() -> Envelope:
    """The default envelope of the case study (bounds derived as the module docstring says)."""
    return Envelope(_DEFAULT_BOUNDS)


def default_scenarios(*, seeds_per_case: int = 4, seed: int = 0) -> list[dict]:
    """The scenario batches of :func:`derive_envelope`, one ``ClosedLoop.simulate`` call each.

    Returns a list of ``{"turbulence": str, "kwargs": dict}`` (``kwargs`` for ``simulate`` with
    ``duration=60``), one per turbulence intensity, each with ``9 * seeds_per_case`` flights.
    """
    rng = np.random.default_rng(seed)
    deg = np.pi / 180.0
    cases = list(itertools.product((-MAX_FPA_DEG, 0.0, MAX_FPA_DEG),
                                   (-MAX_HEADING_CHANGE_DEG, 0.0, MAX_HEADING_CHANGE_DEG)))
    out = []
    for k, turbulence in enumerate(("light", "moderate")):
        fpa, heading = [], []
        for gamma, change in cases:
            for _ in range(seeds_per_case):
                fpa.append(np.array([0.0, gamma, gamma, gamma, 0.0, 0.0]) * deg)
                heading.append(np.array([0.0, 0.0, change, change, change, change]) * deg)
        n = len(fpa)
        direction = rng.uniform(0.0, 2.0 * np.pi, n)
        speed = MAX_STEADY_WIND * np.sqrt(rng.uniform(0.0, 1.0, n))
        wind = np.stack([speed * np.cos(direction), speed * np.sin(direction), np.zeros(n)], axis=1)
        out.append({"turbulence": turbulence,
                    "kwargs": dict(steady_wind=wind, fpa_points=np.array(fpa),
                                   heading_points=np.array(heading), duration=60.0,
                                   seed=seed + 1 + k)})
    return out


def flight_variables(loop: ClosedLoop, x_bar: np.ndarray, u_bar: np.ndarray) -> np.ndarray:
    """Absolute values of :data:`ENVELOPE_NAMES` from deviation histories, shape (..., 15).

    ``x_bar`` is the state relative to the path (:func:`~lftgym.systems.uas.reference.relative_state`)
    where H is to be checked; on a straight reference at heading 0 that is the deviation itself.
    """
    return np.concatenate([x_bar[..., :9] + loop.trim.x[:9], u_bar + loop.trim.u], axis=-1)


def _round_out(value: float, up: bool) -> float:
    if value == 0.0:
        return 0.0
    digits = 1 - int(np.floor(np.log10(abs(value))))
    scale = 10.0 ** digits
    return float((np.ceil if up else np.floor)(value * scale) / scale)


def derive_envelope(*, seeds_per_case: int = 4, seed: int = 0, margin: float = MARGIN
                    ) -> tuple[Envelope, dict]:
    """Fly :func:`default_scenarios` and return the envelope they span (with margin) and a report.

    The report holds the raw ``min``/``max`` per variable, the number of flights and whether any
    diverged.
    """
    lows, highs, n_flights, diverged = [], [], 0, 0
    for scenario in default_scenarios(seeds_per_case=seeds_per_case, seed=seed):
        loop = ClosedLoop(turbulence=scenario["turbulence"])
        flight = loop.simulate(**scenario["kwargs"])
        values = flight_variables(loop, relative_state(flight.x_bar, flight.tracking_error), flight.u_bar)
        lows.append(values.min(axis=(0, 1)))
        highs.append(values.max(axis=(0, 1)))
        n_flights += values.shape[0]
        diverged += int(flight.diverged.sum())
    lo, hi = np.min(lows, axis=0), np.max(highs, axis=0)
    pad = margin * (hi - lo)
    bounds = {name: (_round_out(a - m, up=False), _round_out(b + m, up=True))
              for name, a, b, m in zip(ENVELOPE_NAMES, lo, hi, pad)}
    report = {"min": dict(zip(ENVELOPE_NAMES, lo)), "max": dict(zip(ENVELOPE_NAMES, hi)),
              "flights": n_flights, "diverged": diverged}
    return Envelope(bounds), report


def main(argv: list[str] | None = None) -> None:
    """Command line: re-derive the default envelope and print it (``python -m ...envelope``)."""
    parser = argparse.ArgumentParser(description="Derive the default UAS envelope from closed-loop flights.")
    parser.add_argument("--seeds-per-case", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env, report = derive_envelope(seeds_per_case=args.seeds_per_case, seed=args.seed)
    print(f"{report['flights']} flights of 60 s, {report['diverged']} diverged; margin {MARGIN:.0%}")
    print(f"{'variable':>9} {'min seen':>12} {'max seen':>12} {'lower':>10} {'upper':>10}")
    for name, (a, b) in env.bounds().items():
        print(f"{name:>9} {report['min'][name]:12.5g} {report['max'][name]:12.5g} {a:10.4g} {b:10.4g}")
    print("_DEFAULT_BOUNDS = {" + ", ".join(f'"{n}": ({a!r}, {b!r})' for n, (a, b) in env.bounds().items()) + "}")


if __name__ == "__main__":
    main()
