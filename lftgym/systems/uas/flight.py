"""The case study's demo flight: 60 s in light turbulence, a 10 deg climb and a 90 deg turn.

``python -m lftgym.systems.uas.flight [--out-dir DIR]`` prints the eigenvalues of the discrete
closed loop linearised at trim, the largest tracking errors and whether the flight stays in
:func:`~lftgym.systems.uas.envelope.default_envelope`, and saves a plot of the flight
(``uas_flight.png``). :func:`run_flight` does the same for a caller (the ``lftgym`` command).

Scenario: straight and level trim at 25 m/s, no steady wind, light Dryden turbulence, seed 0.
Flight-path angle (control points every 12 s, linear): 0, 10, 10, 10, 0, 0 deg (climb from
0-12 s, level off 36-48 s). Heading: 0, 0, 90, 90, 90, 90 deg (a 90 deg turn from 12 to 24 s,
7.5 deg/s).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lftgym.systems.uas.closed_loop import ClosedLoop, Flight
from lftgym.systems.uas.envelope import ENVELOPE_NAMES, default_envelope, flight_variables

DURATION = 60.0
FPA_POINTS_DEG = (0.0, 10.0, 10.0, 10.0, 0.0, 0.0)
HEADING_POINTS_DEG = (0.0, 0.0, 90.0, 90.0, 90.0, 90.0)


def demo_flight(loop: ClosedLoop | None = None, *, duration: float = DURATION,
                seed: int = 0) -> tuple[ClosedLoop, Flight]:
    """Fly the demo scenario (one trajectory); returns the loop and the :class:`Flight`."""
    loop = ClosedLoop(turbulence="light") if loop is None else loop
    deg = np.pi / 180.0
    flight = loop.simulate(steady_wind=np.zeros((1, 3)), fpa_points=np.array([FPA_POINTS_DEG]) * deg,
                           heading_points=np.array([HEADING_POINTS_DEG]) * deg, duration=duration,
                           seed=seed)
    return loop, flight


def summarise(loop: ClosedLoop, flight: Flight) -> dict:
    """Eigenvalues at trim, tracking errors and envelope membership of a one-trajectory flight."""
    linear = loop.linear_closed_loop()
    poles = linear.poles
    env = default_envelope()
    values = env.select(flight_variables(loop, flight.x_bar, flight.u_bar), ENVELOPE_NAMES)[0]
    inside = env.contains(values)
    err = flight.tracking_error[0]
    pos = np.linalg.norm(err[:, 9:12], axis=1)
    # 1 = on the boundary: max over the flight of |value - centre| / half-width, per variable.
    usage = np.abs(values - env.center).max(axis=0) / (0.5 * env.width)
    return {
        "eigenvalues": poles[np.argsort(-np.abs(poles))],
        "spectral_radius": float(np.abs(poles).max()),
        "schur_stable": linear.is_stable(),
        "max_position_error_m": float(pos.max()),
        "rms_position_error_m": float(np.sqrt(np.mean(pos**2))),
        "max_abs_error_along_cross_down_m": np.abs(err[:, 9:12]).max(axis=0).tolist(),
        "max_heading_error_deg": float(np.degrees(np.abs(err[:, 8]).max())),
        "inside_envelope": bool(inside.all()),
        "fraction_inside_envelope": float(inside.mean()),
        "envelope_usage": dict(zip(env.names, usage.round(3).tolist())),
        "diverged": bool(flight.diverged[0]),
    }


def plot_flight(loop: ClosedLoop, flight: Flight, path: Path) -> Path:
    """Save a six-panel plot of a one-trajectory flight (matplotlib, Agg backend)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = flight.time
    x = flight.x_bar[0] + loop.trim_state(t)
    r = flight.reference
    deg = np.degrees
    fig, ax = plt.subplots(3, 2, figsize=(12, 10))
    ax[0, 0].plot(r.position[0, :, 1], r.position[0, :, 0], "k--", label="reference")
    ax[0, 0].plot(x[:, 10], x[:, 9], label="flight")
    ax[0, 0].set(xlabel="east (m)", ylabel="north (m)", title="ground track", aspect="equal")
    ax[0, 0].legend()
    ax[0, 1].plot(t, -r.position[0, :, 2], "k--", label="reference")
    ax[0, 1].plot(t, -x[:, 11], label="flight")
    ax[0, 1].set(xlabel="t (s)", ylabel="altitude (m)", title="altitude")
    ax[0, 1].legend()
    err = flight.tracking_error[0]
    for i, name in enumerate(("along", "cross", "down")):
        ax[1, 0].plot(t, err[:, 9 + i], label=name)
    ax[1, 0].set(xlabel="t (s)", ylabel="m", title="position tracking error (path frame)")
    ax[1, 0].legend()
    for i, name in ((6, "phi"), (7, "theta"), (8, "psi")):
        ax[1, 1].plot(t, deg(x[:, i]), label=name)
        ax[1, 1].plot(t, deg(r.state[0, :, i]), "k:", lw=0.8)
    ax[1, 1].set(xlabel="t (s)", ylabel="deg", title="attitude (dotted: reference)")
    ax[1, 1].legend()
    act = flight.actuators[0]
    for i, name in enumerate(("elevator", "aileron", "rudder")):
        ax[2, 0].plot(t, deg(act[:, i]), label=name)
    ax[2, 0].set(xlabel="t (s)", ylabel="deg", title="control surfaces")
    ax[2, 0].legend()
    ax[2, 1].plot(t, act[:, 3], label="throttle")
    ax[2, 1].set(xlabel="t (s)", ylabel="throttle", title="throttle")
    fig.suptitle("Aerosonde closed loop: light turbulence, 10 deg climb, 90 deg turn")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_flight(out_dir) -> dict:
    """Fly the demo, print its summary, save ``uas_flight.png`` in ``out_dir``; return the summary."""
    loop, flight = demo_flight()
    summary = summarise(loop, flight)
    summary["plot"] = str(plot_flight(loop, flight, Path(out_dir) / "uas_flight.png"))
    print(format_summary(summary))
    return summary


def format_summary(summary: dict) -> str:
    """Readable text of :func:`summarise`'s result."""
    ev = summary["eigenvalues"]
    lines = [f"discrete closed loop at trim (dt = 0.02 s): {ev.size} eigenvalues, spectral radius "
             f"{summary['spectral_radius']:.6f} -> {'Schur stable' if summary['schur_stable'] else 'UNSTABLE'}"]
    lines += ["  " + "  ".join(f"{z.real:+.5f}{z.imag:+.5f}j" for z in ev[i:i + 4]) for i in range(0, ev.size, 4)]
    a, c, d = summary["max_abs_error_along_cross_down_m"]
    lines += [f"60 s flight: max position tracking error {summary['max_position_error_m']:.3f} m "
              f"(rms {summary['rms_position_error_m']:.3f} m; along {a:.3f}, cross {c:.3f}, down {d:.3f} m), "
              f"max heading error {summary['max_heading_error_deg']:.2f} deg",
              f"inside the default envelope: {summary['inside_envelope']} "
              f"({summary['fraction_inside_envelope']:.1%} of samples); diverged: {summary['diverged']}"]
    if "plot" in summary:
        lines.append(f"plot saved to {summary['plot']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m lftgym.systems.uas.flight [--out DIR]``; returns the exit status.

    The output folder is checked before the flight is flown; Ctrl-C stops it with one line.
    """
    import sys

    from lftgym._cli import heartbeat, run_command, writable_folder
    parser = argparse.ArgumentParser(description="Fly the 60 s UAS demo flight and plot it.")
    parser.add_argument("--out", "--out-dir", dest="out_dir", default=".", help="folder for uas_flight.png")
    args = parser.parse_args(argv)

    def body() -> None:
        writable_folder(args.out_dir)
        print(f"flying the {DURATION:g} s demo flight (light turbulence, dt = 0.02 s) ...",
              file=sys.stderr, flush=True)
        with heartbeat("flight", every=5.0):
            run_flight(args.out_dir)

    return run_command(body, interrupted="nothing was saved (the plot is written at the end)")


if __name__ == "__main__":
    raise SystemExit(main())
