"""Closed-loop simulation speed: the batched RK4 loop against scipy's solve_ivp, one flight at a time.

Both run the same sampled closed loop (:class:`lftgym.systems.uas.closed_loop.ClosedLoop`: the
same controller, actuators, aerodynamics, wind and noise, with ``F, M`` held over each sample);
they differ only in how the rigid-body EOM is integrated over each interval ``dt``:

- batched: all flights at once, fixed-step RK4 (``RK4_SUBSTEPS`` per sample), numpy;
- reference: ``scipy.integrate.solve_ivp`` (DOP853, ``rtol = 1e-10``, ``atol = 1e-10``) on each
  interval, one flight at a time (batch of 1), i.e. the continuous-time EOM with held inputs.

solve_ivp is slow, so it runs a representative subset of the flights (``--ivp-flights``, spread
over the batch) and its rate is extrapolated from the subset; the largest state difference is
taken over that subset. Usage::

    python benchmarks/bench_closed_loop.py [--flights 64] [--duration 30] [--ivp-flights 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from lftgym.systems.uas.closed_loop import RK4_SUBSTEPS, ClosedLoop
from lftgym.systems.uas.eom import eom_derivative
from lftgym.systems.uas.reference import control_point_values


def scenarios(n: int, steps: int, dt: float, seed: int) -> dict:
    """Random references from trim (6 linear control points, the first at trim; |fpa| <= 10 deg,
    heading steps of up to 30 deg, |heading| <= 90 deg), steady wind up to 3 m/s, noise."""
    rng = np.random.default_rng(seed)
    deg = np.pi / 180.0
    t = np.arange(steps) * dt
    fpa_points = rng.uniform(-10, 10, (n, 6)) * deg
    fpa_points[:, 0] = 0.0
    heading_points = np.cumsum(rng.uniform(-30, 30, (n, 6)), axis=1)
    heading_points = (heading_points - heading_points[:, :1]).clip(-90, 90) * deg
    fpa = control_point_values(fpa_points, t, steps * dt)
    heading = control_point_values(heading_points, t, steps * dt)
    angle = rng.uniform(0, 2 * np.pi, n)
    speed = 3.0 * rng.uniform(0, 1, n)
    wind = np.stack([speed * np.cos(angle), speed * np.sin(angle), np.zeros(n)], axis=1)
    return dict(fpa=fpa, heading=heading, steady_wind=wind,
                turbulence_noise=rng.standard_normal((n, steps, 3)),
                sensor_noise=rng.standard_normal((n, steps, 12)))


def ivp_loop(loop: ClosedLoop) -> ClosedLoop:
    """The same closed loop with the EOM integrated by solve_ivp over each interval."""
    x_trim, u_trim = loop.trim.x, loop.trim.u
    shift = loop.trim_state(loop.dt)

    def step(x_bar, u_bar):
        out = np.empty_like(x_bar)
        for i in range(x_bar.shape[0]):
            u = u_bar[i] + u_trim
            sol = solve_ivp(lambda t, x: eom_derivative(x, u), (0.0, loop.dt), x_bar[i] + x_trim,
                            method="DOP853", rtol=1e-10, atol=1e-10)
            out[i] = sol.y[:, -1] - shift
        return out

    return ClosedLoop(airspeed=loop.trim.airspeed, dt=loop.dt, turbulence="light",
                      controller=loop.controller, eom_step=step)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=64)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--ivp-flights", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    loop = ClosedLoop(turbulence="light")
    steps = int(round(args.duration / loop.dt))
    sc = scenarios(args.flights, steps, loop.dt, args.seed)
    loop.advance(loop.initial_state(args.flights), steps=5,
                 **{k: (v[:, :5] if np.ndim(v) >= 2 and k != "steady_wind" else v) for k, v in sc.items()})

    t0 = time.perf_counter()
    _, batched = loop.advance(loop.initial_state(args.flights), steps=steps, **sc)
    t_batch = time.perf_counter() - t0

    reference = ivp_loop(loop)
    subset = np.unique(np.linspace(0, args.flights - 1, args.ivp_flights).round().astype(int))
    diff = 0.0
    t0 = time.perf_counter()
    for i in subset:
        one = {k: v[i:i + 1] for k, v in sc.items()}
        _, seg = reference.advance(reference.initial_state(1), steps=steps, **one)
        diff = max(diff, float(np.abs(seg.x_bar[0] - batched.x_bar[i]).max()))
    t_ivp = time.perf_counter() - t0

    rate_batch = args.flights / t_batch
    rate_ivp = subset.size / t_ivp
    print(f"closed-loop UAS, {args.flights} flights of {args.duration:g} s ({steps} samples of "
          f"{loop.dt} s), light turbulence, random climbs/turns and steady wind")
    print(f"{'method':<46} {'wall (s)':>10} {'flights/s':>11}")
    print(f"{'batched RK4 (' + str(RK4_SUBSTEPS) + ' substep/sample), all flights at once':<46} "
          f"{t_batch:10.3f} {rate_batch:11.2f}")
    print(f"{'solve_ivp DOP853 rtol=atol=1e-10, one at a time':<46} {t_ivp:10.3f} {rate_ivp:11.3f}"
          f"   ({subset.size} flights run, rate extrapolated)")
    print(f"speed-up: {rate_batch / rate_ivp:.0f}x; largest state difference over the "
          f"{subset.size} compared flights (all 12 x_bar, all samples): {diff:.3e}; "
          f"diverged: {int(batched.diverged.sum())}")


if __name__ == "__main__":
    main()
