"""Forward runs and adjoints of the UAS pairs (:class:`lftgym.envs.uas_pair.UASPair`).

The adjoint of the map ``d -> delta y`` is a reverse recursion through one sample of each closed
loop, :func:`loop_step` (:meth:`lftgym.systems.uas.closed_loop.ClosedLoop.step` on flattened
states: one code path for the physics), ``lambda(k) = F_s(k)^T lambda(k+1) + (+-1) E^T w(k)``,
``g(k) = F_d(k)^T lambda(k+1)``, two ways:

- compiled (the default where JAX is available, :mod:`lftgym.backend`): the forward run is the
  pair's own (the loops' compiled time loops, segment by segment, keeping each sample's loop
  state) and each sample's vector-Jacobian product ``F^T lambda`` is taken by reverse mode
  (``jax.vjp`` of the sample, recomputed from the kept state in a reversed compiled loop);
- numpy (the reference): the Jacobians of each sample by complex step (exact to rounding: the EOM,
  aerodynamics, propulsion, wind rotation, controller and Dryden filters are complex-step safe,
  the actuators' saturations are ``np.clip``, whose complex form passes the imaginary part where
  a limit is not active and zeroes it where it is; the heading wrap is applied to the real part).

The tests hold the two to each other and the forward run to ``env.evaluate``. The validity rule
of the UAS envs (a run counts up to its last valid sample) is :meth:`UASPair.validity`; the
adjoint sees zero cotangents after the prefix, and a sample whose successor lies beyond it passes
no cotangent back (the product with a zero cotangent, taken as zero even where a diverging
sample's Jacobian is not finite).
"""

from __future__ import annotations

import weakref

import numpy as np

from lftgym.backend import Scan, array_namespace, jax_module
from lftgym.envs.pairs import PairTrajectory

#: simulations one forward run plus its adjoint are charged on the numpy path: the largest
#: ``grad/evaluate`` of ``benchmarks/bench_gradients.py --problems uas --batch 1 8`` (1.8-1.9 at
#: batch 1, 5.2-9.0 at batch 8 in two runs on the shared development machine), rounded up
NUMPY_GRADIENT_COST = 10
#: the same on the compiled path (4.41 at batch 1, 2.96 at batch 8, OPENBLAS_NUM_THREADS=1), rounded up
COMPILED_GRADIENT_COST = 5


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
    return array_namespace(s).concatenate(following, axis=1), x_bar, u_bar


def _reference(loop, batch: int, steps: int):
    """The reference at trim (flight-path angle at trim, heading 0) over the horizon."""
    from lftgym.systems.uas import reference as ref
    fpa = np.full((batch, steps), float(loop.trim.flight_path_angle))
    heading = np.zeros((batch, steps))
    _, seg = ref.advance(loop.trim, ref.initial_reference(loop.trim, batch), fpa, heading, loop.dt)
    return seg.state - loop.trim_state(np.arange(steps) * loop.dt), np.cos(heading), np.sin(heading)


class _LoopAdjoint:
    """The reverse recursion of one loop: compiled (a reversed :class:`~lftgym.backend.Scan` of
    per-sample ``jax.vjp``) or by complex step; built once per loop (loops are shared between
    pairs: :func:`lftgym.envs.uas_pair.reference_loop`)."""

    def __init__(self, loop) -> None:
        self.loop = loop
        self.reverse = Scan(self._sample_vjp, name="the UAS closed loop's adjoint", reverse=True,
                            compiled=loop._scan.compiled)

    def _sample_vjp(self, carry, inputs):
        """One sample of the reverse recursion (JAX arrays): ``lambda(k)`` from ``lambda(k+1)``."""
        jnp = jax_module().numpy
        (lam,), (s, d_k, ref_k, cos_k, sin_k, w_k, pass_k) = carry, inputs
        _, vjp = jax_module().vjp(lambda s_, d_: loop_step(self.loop, s_, d_, ref_k, cos_k, sin_k)[0], s, d_k)
        cot_s, cot_d = vjp(lam)
        cot_s = jnp.where(pass_k[:, None], cot_s, 0.0)
        return (cot_s.at[:, :12].add(w_k),), (jnp.where(pass_k[:, None], cot_d, 0.0),)

    def adjoint_compiled(self, lam, states, d, reference, w, passes):
        """``(lambda(start), g)`` over one chunk of samples, from ``lambda`` after it."""
        (lam,), (g,) = self.reverse((lam,), (states, d, *reference, w, passes))
        return lam, g

    def adjoint_numpy(self, lam, states, d, reference, w, passes):
        """:meth:`adjoint_compiled` by complex-step Jacobians of each sample (the reference)."""
        from lftgym.envs.pairs import _COMPLEX_STEP
        ref_bar, cos_h, sin_h = reference
        batch, steps, n_s = states.shape
        m = n_s + d.shape[2]
        probe = 1j * _COMPLEX_STEP * np.eye(m)
        rows = np.repeat(np.arange(batch), m)
        g = np.zeros((batch, steps, d.shape[2]))
        for k in range(steps - 1, -1, -1):
            z = (np.concatenate([states[:, k], d[:, k]], axis=1)[:, None, :] + probe).reshape(-1, m)
            with np.errstate(all="ignore"):
                s_next, _, _ = loop_step(self.loop, z[:, :n_s], z[:, n_s:], ref_bar[rows, k],
                                         cos_h[rows, k], sin_h[rows, k])
            jac = s_next.imag.reshape(batch, m, n_s) / _COMPLEX_STEP
            jac = np.where(passes[:, k, None, None], jac, 0.0)   # no NaN from beyond the prefix
            cot = np.einsum("bjo,bo->bj", jac, lam)
            lam = cot[:, :n_s].copy()
            lam[:, :12] += w[:, k]                      # x_bar(k) is the output of sample k
            g[:, k] = cot[:, n_s:]
        return lam, g


_ADJOINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _loop_adjoint(loop) -> _LoopAdjoint:
    if loop not in _ADJOINTS:
        _ADJOINTS[loop] = _LoopAdjoint(loop)
    return _ADJOINTS[loop]


class UASAdjoint:
    """``simulate`` and ``adjoint`` (the :class:`ErrorPair` protocol's gradient part) of a UASPair.

    The forward run is the pair's own (:meth:`UASPair.advance`'s loops, segment by segment: the
    same compiled loop as ``env.evaluate``, so a gradient compiles only its reverse recursion),
    and the reverse recursion runs over the same segments, last first.

    Parameters
    ----------
    pair : UASPair
    segment_steps : int, optional
        Samples per forward call and reverse call (default the pair's segment length): the env's
        segment length shares ``evaluate``'s compiled loop.

    Attributes
    ----------
    linear : bool
        False (saturations, angles, the nonlinear EOM).
    compiled : bool
        Whether the compiled path runs (both loops compiled), else the numpy reference.
    gradient_cost : int
        Simulations one forward run plus its adjoint are charged on the path that runs:
        :data:`COMPILED_GRADIENT_COST` or :data:`NUMPY_GRADIENT_COST` (measured, see there).
    """

    linear = False

    def __init__(self, pair, segment_steps: int | None = None) -> None:
        self.pair = pair
        self.loops = [pair.reference] + ([pair.model] if pair.model is not None else [])
        self._adjoints = [_loop_adjoint(loop) for loop in self.loops]
        self.segment_steps = int(segment_steps or pair.default_segmentation[1])

    @property
    def compiled(self) -> bool:
        return all(a.reverse.compiled and a.loop._scan.compiled for a in self._adjoints)

    @property
    def gradient_cost(self) -> int:
        return COMPILED_GRADIENT_COST if self.compiled else NUMPY_GRADIENT_COST

    def _chunks(self, steps: int) -> list[slice]:
        return [slice(k, min(k + self.segment_steps, steps)) for k in range(0, steps, self.segment_steps)]

    def simulate(self, d: np.ndarray, noise=None) -> PairTrajectory:
        """Both loops over ``d`` (batch, N, 18), keeping each sample's loop states."""
        pair = self.pair
        batch, steps = d.shape[:2]
        states, xs, us, alive = [], [], [], []
        for loop in self.loops:
            state, segs = loop.initial_state(batch), []
            for chunk in self._chunks(steps):
                state, seg = pair._run(loop, state, d[:, chunk], chunk.start)
                segs.append(seg)
            states.append(np.concatenate([seg.states for seg in segs], axis=1))
            xs.append(states[-1][..., :12])
            us.append(np.concatenate([seg.u_bar for seg in segs], axis=1))
            alive.append(np.concatenate([seg.alive for seg in segs], axis=1))
        with np.errstate(all="ignore"):
            valid, reason, left = pair.validity(xs, us, alive)
            dy = xs[0] - xs[1] if len(xs) > 1 else xs[0]
        diverged = np.zeros(batch, dtype=bool)                  # a diverging row has ended instead
        dy = np.where(valid[:, :, None], dy, 0.0)
        return PairTrajectory(np.where(valid[:, :, None], d, 0.0), dy,
                              {"states": states, "reference": _reference(pair.reference, batch, steps), "d": d},
                              diverged, left, noise, valid, reason)

    def adjoint(self, trajectory: PairTrajectory, cotangent: np.ndarray) -> np.ndarray:
        """The reverse recursion of the module docstring, per loop (+ for the reference, - for the
        model: ``delta y = x_ref - x_mod``), from ``lambda_l(N) = 0``; cotangents after the valid
        prefix are zero, and sample ``k`` passes its cotangent back only if ``k + 1`` is valid."""
        info, valid = trajectory.states, trajectory.valid
        d = info["d"]
        w = np.where(valid[:, :, None], np.asarray(cotangent, dtype=float), 0.0)
        passes = np.concatenate([valid[:, 1:], np.zeros((valid.shape[0], 1), dtype=bool)], axis=1)
        g = np.zeros(d.shape)
        for index, (adj, hist) in enumerate(zip(self._adjoints, info["states"])):
            sign = 1.0 if index == 0 else -1.0
            run = adj.adjoint_compiled if self.compiled else adj.adjoint_numpy
            lam = np.zeros(hist[:, 0].shape)
            for chunk in reversed(self._chunks(d.shape[1])):
                lam, part = run(lam, hist[:, chunk], d[:, chunk], tuple(r[:, chunk] for r in info["reference"]),
                                sign * w[:, chunk], passes[:, chunk])
                g[:, chunk] += part
        return np.where(valid[:, :, None], g, 0.0)
