"""Forward runs and adjoints of the UAS pairs (:class:`lftgym.envs.uas_pair.UASPair`).

The adjoint of the map ``d -> delta y`` is a reverse recursion through the Jacobians of one
sample of the closed loop, each taken by complex step (exact to rounding: the EOM, aerodynamics,
propulsion, wind rotation, controller and Dryden filters are complex-step safe, the actuators'
saturations are ``np.clip``, whose complex form passes the imaginary part where a limit is not
active and zeroes it where it is; the heading wrap is applied to the real part). One sample is
:meth:`lftgym.systems.uas.closed_loop.ClosedLoop.step`, the body of ``ClosedLoop.advance``
(:func:`loop_step` only flattens its states): one code path for the physics. The forward run
here steps it sample by sample and keeps the states; the tests check that it reproduces
``env.evaluate`` to rounding.

The validity rule of the UAS envs (a run counts up to its last valid sample) is
:meth:`UASPair.validity`; the adjoint sees zero cotangents after the prefix.
"""

from __future__ import annotations

import numpy as np

from lftgym.envs.pairs import PairTrajectory


def loop_sizes(loop) -> tuple[int, int, int, int]:
    """Sizes of the flat loop state ``[x_bar, actuators, controller, dryden]``."""
    return 12, 4, loop.controller.n_states, loop._Aw.shape[0]


def loop_step(loop, s: np.ndarray, d: np.ndarray, ref_bar: np.ndarray, cos_h: np.ndarray,
              sin_h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample of a :class:`ClosedLoop` for a batch of flat states (real or complex).

    Parameters
    ----------
    loop : ClosedLoop
    s : array (rows, n_s)
        ``[x_bar (12), actuators (4), controller, dryden]``.
    d : array (rows, 18)
        The normalised disturbance of this sample.
    ref_bar, cos_h, sin_h : arrays (rows, 12), (rows,), (rows,)
        The reference relative to the moving trim and the reference heading's cosine and sine.

    Returns
    -------
    s_next : array (rows, n_s)
    x_bar, u_bar : arrays (rows, 12), (rows, 6)
        The EOM deviation before the step and the force/moment deviation held over it.
    """
    n_x, n_a, n_c, _ = loop_sizes(loop)
    x_bar, act = s[:, :n_x], s[:, n_x:n_x + n_a]
    ctrl, eta = s[:, n_x + n_a:n_x + n_a + n_c], s[:, n_x + n_a + n_c:]
    noise_path = loop._to_path_frame(d[:, 6:] * loop.measurement_sigmas, cos_h, sin_h, wrap=False)
    following, u_bar, _ = loop.step(x_bar, act, ctrl, eta, ref_bar=ref_bar, cos_h=cos_h, sin_h=sin_h,
                                    noise_path=noise_path, wind=d[:, :3], drive=d[:, 3:6] @ loop._Bw.T)
    return np.concatenate(following, axis=1), x_bar, u_bar


def _reference(loop, batch: int, steps: int):
    """The reference at trim (flight-path angle at trim, heading 0) over the horizon."""
    from lftgym.systems.uas import reference as ref
    fpa = np.full((batch, steps), float(loop.trim.flight_path_angle))
    heading = np.zeros((batch, steps))
    _, seg = ref.advance(loop.trim, ref.initial_reference(loop.trim, batch), fpa, heading, loop.dt)
    return seg.state - loop.trim_state(np.arange(steps) * loop.dt), np.cos(heading), np.sin(heading)


def _initial(loop, batch: int) -> np.ndarray:
    state = loop.initial_state(batch)
    return np.concatenate([state.x_bar, state.actuators, state.controller, state.dryden], axis=1)


class UASAdjoint:
    """``simulate`` and ``adjoint`` (the :class:`ErrorPair` protocol's gradient part) of a UASPair.

    Parameters
    ----------
    pair : UASPair

    Attributes
    ----------
    linear : bool
        False (saturations, angles, the nonlinear EOM).
    gradient_cost : int
        Simulations one forward run plus its adjoint are charged: the forward run, and the
        complex-step Jacobians of the step map (``n_s + 18`` directions per loop, batched in one
        call per sample) with the reverse recursion. ``benchmarks/bench_gradients.py --problems
        uas --batch 1 8`` measured 1.8-1.9 (batch 1) and 5.2-9.0 (batch 8) times ``evaluate`` per
        row in two runs on the shared development machine; the charge is the largest, rounded up.
    """

    linear = False
    gradient_cost = 10

    def __init__(self, pair) -> None:
        self.pair = pair
        self.loops = [pair.reference] + ([pair.model] if pair.model is not None else [])

    def simulate(self, d: np.ndarray, noise=None) -> PairTrajectory:
        """Both loops over ``d`` (batch, N, 18), keeping each sample's flat states."""
        pair = self.pair
        batch, steps = d.shape[:2]
        ref_bar, cos_h, sin_h = _reference(pair.reference, batch, steps)
        states, xs, us = [], [], []
        with np.errstate(all="ignore"):
            for loop in self.loops:
                s = _initial(loop, batch)
                hist = np.empty((batch, steps, s.shape[1]))
                x_hist, u_hist = np.empty((batch, steps, 12)), np.empty((batch, steps, 6))
                for k in range(steps):
                    hist[:, k] = s
                    s, x_hist[:, k], u_hist[:, k] = loop_step(loop, s, d[:, k], ref_bar[:, k],
                                                              cos_h[:, k], sin_h[:, k])
                states.append(hist)
                xs.append(x_hist)
                us.append(u_hist)
        valid, reason, left = pair.validity(xs, us)
        diverged = np.zeros(batch, dtype=bool)                  # a diverging row has ended instead
        dy = xs[0] - xs[1] if len(xs) > 1 else xs[0]
        dy = np.where(valid[:, :, None], dy, 0.0)
        return PairTrajectory(np.where(valid[:, :, None], d, 0.0), dy,
                              {"states": states, "reference": (ref_bar, cos_h, sin_h), "d": d},
                              diverged, left, noise, valid, reason)

    def adjoint(self, trajectory: PairTrajectory, cotangent: np.ndarray) -> np.ndarray:
        """Reverse recursion through the complex-step Jacobians of :func:`loop_step`, per loop:
        ``lambda_l(k) = F_s(k)^T lambda_l(k+1) + (+-1) E^T w(k)`` (``E`` picks x_bar, the output;
        + for the reference, - for the model) and ``g(k) = sum_l F_d(k)^T lambda_l(k+1)``, from
        ``lambda_l(N) = 0``; cotangents after the valid prefix are zero."""
        from lftgym.envs.pairs import _COMPLEX_STEP
        info, valid = trajectory.states, trajectory.valid
        d = info["d"]
        ref_bar, cos_h, sin_h = info["reference"]
        w = np.where(valid[:, :, None], np.asarray(cotangent, dtype=float), 0.0)
        batch, steps = d.shape[:2]
        g = np.zeros((batch, steps, d.shape[2]))
        for index, (loop, hist) in enumerate(zip(self.loops, info["states"])):
            sign = 1.0 if index == 0 else -1.0           # delta y = x_ref - x_mod
            n_s = hist.shape[2]
            m = n_s + d.shape[2]
            probe = 1j * _COMPLEX_STEP * np.eye(m)
            lam = np.zeros((batch, n_s))
            rows = np.repeat(np.arange(batch), m)
            for k in range(steps - 1, -1, -1):
                z = (np.concatenate([hist[:, k], d[:, k]], axis=1)[:, None, :] + probe).reshape(-1, m)
                with np.errstate(all="ignore"):
                    s_next, _, _ = loop_step(loop, z[:, :n_s], z[:, n_s:], ref_bar[rows, k],
                                             cos_h[rows, k], sin_h[rows, k])
                jac = s_next.imag.reshape(batch, m, n_s) / _COMPLEX_STEP
                jac = np.where(valid[:, k, None, None], jac, 0.0)   # no NaN from beyond the prefix
                cot = np.einsum("bjo,bo->bj", jac, lam)
                lam = cot[:, :n_s]
                lam[:, :12] += sign * w[:, k]            # x_bar(k) is the output of sample k
                g[:, k] += cot[:, n_s:]
        return np.where(valid[:, :, None], g, 0.0)
