"""The compiled (JAX) simulators and adjoints against the numpy reference, for every error pair.

Tolerance 1e-9 relative: both paths run the same operations on the same model definition
(:mod:`lftgym.backend`); they differ only in XLA's reassociation of sums and its own
implementations of sin, cos, exp, arctan and sqrt (within a few ulp of libm's), which a stable
closed loop carries to about 1e-13 of the trajectory's size. A modelling difference between
the paths would show at 1e-4 or more, so 1e-9 leaves four orders of headroom both ways.
"""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.backend import compiled_available
from lftgym.envs.uas_gradients import UASAdjoint
from lftgym.envs.uas_pair import UASPair
from lftgym.polylpv import PolyLPV
from lftgym.systems.uas.closed_loop import ClosedLoop, linear_eom_step
from lftgym.systems.uas.controller import discrete_eom
from lftgym.systems.uas.trim import trim

pytestmark = pytest.mark.skipif(not compiled_available(), reason="JAX is not installed")
TOL = 1e-9
STEPS = 60


def _encoder(rng):
    """A trim-exact tanh encoder of 3 scheduling parameters to m = 2 with a linear path (the CFNN's form)."""
    from pipeline.cfnn.reduced import Encoder
    W1 = np.zeros((3, 18))
    W1[0, 0], W1[1, 6], W1[2, 7] = 1.0, 1.0, 1.0              # p, phi, theta
    W1[:, 3:6] = 0.05 * rng.standard_normal((3, 3))
    return Encoder(W1, [(rng.standard_normal((4, 3)), rng.standard_normal(4)),
                        (rng.standard_normal((2, 4)), rng.standard_normal(2))],
                   shift=np.zeros(3), scale=np.full(3, 0.2), nx=12, trim_exact=True,
                   linear=0.3 * rng.standard_normal((2, 3)))


def _lpv_models():
    """A full LPV model in 3 scheduling parameters rho = W1 z_bar as a plain numpy map (the compiled
    loop calls it on the host) and its CFNN reduction to m = 2, scheduled as the study does
    (pipeline.study.study._scheduling of the encoder: traced into the compiled loop)."""
    from pipeline.cfnn.reduced import expand_lpv
    from pipeline.study.study import _scheduling
    rng = np.random.default_rng(3)
    Ad, Bd = discrete_eom(trim(25.0), 0.02)
    terms = {(0, 0, 0): np.hstack([Ad, Bd])}
    for exp in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (2, 0, 0), (1, 1, 0), (0, 1, 2)):
        terms[exp] = 1e-3 * rng.standard_normal((12, 18))
    full = PolyLPV(("rho1", "rho2", "rho3"), terms, 12, 6)
    encoder = _encoder(rng)
    reduced = expand_lpv(full, 0.1 * rng.standard_normal((3, 2)), np.zeros(3))
    of_full = lambda x, u: np.concatenate([x, u], axis=-1) @ encoder.W1.T  # noqa: E731
    return {"full": (full, of_full), "reduced": (reduced, _scheduling(encoder))}


MODELS = ("linear", "reduced", "full")
CASES = [("gain", "linear")] + [(kind, m) for kind in ("iqc", "eom") for m in MODELS]


@pytest.fixture(scope="module")
def lpv_models():
    return _lpv_models()


def _pairs(kind, model, lpv_models):
    kw = {} if model == "linear" else dict(zip(("model", "scheduling"), lpv_models[model]))
    return [UASPair(kind=kind, compiled=c, **kw) for c in (True, False)]


def _disturbance(pair, batch=3, scale=0.5):
    rng = np.random.default_rng(1)
    box = np.array([pair.default_bounds[n][1] for n in pair.signal_names])
    return scale * rng.uniform(-1.0, 1.0, (batch, STEPS, len(box))) * box


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("kind,model", CASES)
def test_compiled_pair_and_adjoint_agree_with_numpy(kind, model, lpv_models, caplog):
    """The full model's plain numpy scheduling map runs on the host (one log line), the reduced
    model's encoder is traced into the compiled loop (no such line); both agree with numpy."""
    import logging
    fast, slow = _pairs(kind, model, lpv_models)
    assert fast.reference._scan.compiled and not slow.reference._scan.compiled
    d = _disturbance(fast)
    with caplog.at_level(logging.INFO, logger="lftgym.backend"):
        segs = [p.advance(p.initial(d.shape[0]), d, 0, None)[1] for p in (fast, slow)]
    on_host = sum("is plain numpy" in r.message for r in caplog.records)
    assert on_host == (model == "full")
    assert np.array_equal(segs[0].valid, segs[1].valid) and segs[1].valid.all()
    assert _rel(segs[0].dy, segs[1].dy) <= TOL
    adjoints = [UASAdjoint(p) for p in (fast, slow)]
    assert adjoints[0].compiled and not adjoints[1].compiled
    runs = [a.simulate(d) for a in adjoints]
    assert _rel(runs[0].dy, runs[1].dy) <= TOL and _rel(runs[1].dy, segs[1].dy) <= TOL
    w = np.random.default_rng(2).standard_normal(runs[1].dy.shape)
    g = [a.adjoint(r, w) for a, r in zip(adjoints, runs)]
    assert np.any(g[1] != 0.0) and _rel(g[0], g[1]) <= TOL


def test_encoder_and_study_scheduling_trace_under_jax():
    """The CFNN encoder and the study's scheduling map, jitted, against their numpy values (1e-12
    relative: the same products and tanh, XLA's within a few ulp of libm's); on numpy arrays the
    encoder still returns numpy (the reference path is unchanged)."""
    from lftgym.backend import jax_module
    from pipeline.study.study import _scheduling
    jax = jax_module()
    rng = np.random.default_rng(7)
    encoder = _encoder(rng)
    x, u = 0.3 * rng.standard_normal((5, 12)), 0.3 * rng.standard_normal((5, 6))
    rho = _scheduling(encoder)
    reference = rho(x, u)
    assert type(reference) is np.ndarray and reference.shape == (5, 2)
    assert np.array_equal(encoder(np.zeros((1, 18))), np.zeros((1, 2)))        # trim-exact
    traced = np.asarray(jax.jit(rho)(x, u))
    assert _rel(traced, reference) <= 1e-12
    z = np.concatenate([x, u], axis=-1)
    assert _rel(np.asarray(jax.jit(encoder)(z)), encoder(z)) <= 1e-12
    assert _rel(np.asarray(jax.jit(encoder.from_state)(x)), encoder.from_state(x)) <= 1e-12


def test_compiled_loop_agrees_through_saturation_and_divergence():
    """Strong steady winds: actuators at their position and rate limits (rows 1, 2) and a row that
    diverges and is frozen (row 3: 36 m/s of horizontal wind at 25 m/s airspeed diverges within
    2 s, while [15, 15, 5] m/s does not diverge in 8 s); both paths freeze the same row at the
    same sample and agree everywhere."""
    fast, slow = (ClosedLoop(compiled=c) for c in (True, False))
    wind = np.array([[2.0, 0.0, 0.0], [12.0, -6.0, 0.0], [-6.0, 12.0, 4.0], [25.0, 25.0, 8.0]])
    kw = dict(steady_wind=wind, fpa_points=np.zeros((4, 3)), duration=8.0, seed=5,
              heading_points=np.random.default_rng(4).uniform(-0.5, 0.5, (4, 3)))
    a, b = fast.simulate(**kw), slow.simulate(**kw)
    assert np.array_equal(a.alive, b.alive) and np.array_equal(a.diverged, b.diverged)
    assert b.diverged.tolist() == [False, False, False, True] and not b.alive[3, -1]
    assert _rel(a.x_bar, b.x_bar) <= TOL and _rel(a.u_bar, b.u_bar) <= TOL
    assert _rel(a.states, b.states) <= TOL
    limits = fast.actuators
    rate = np.abs(np.diff(b.actuators[1:3], axis=1)) / (limits.rate_limits * fast.dt)
    at_limit = np.isclose(b.actuators[1:3], limits.upper, rtol=0, atol=1e-12) | np.isclose(
        b.actuators[1:3], limits.lower, rtol=0, atol=1e-12)
    assert at_limit.sum() > 100 and np.sum(rate > 1 - 1e-9) > 5


def test_plain_numpy_models_fall_back_to_numpy_with_one_log_line(caplog):
    """An eom_step that does not trace runs the numpy loop, says so once, and gives its numbers."""
    import logging
    Ad, Bd = discrete_eom(trim(25.0), 0.02)
    plain = lambda x, u: np.asarray(x) @ Ad.T + np.asarray(u) @ Bd.T      # noqa: E731
    with caplog.at_level(logging.INFO, logger="lftgym.backend"):
        loops = [ClosedLoop(eom_step=plain), ClosedLoop(eom_step=linear_eom_step(), compiled=False)]
        kw = dict(steady_wind=np.ones((2, 3)), fpa_points=np.zeros((2, 2)), heading_points=np.zeros((2, 2)),
                  duration=0.5, seed=0)
        flights = [loop.simulate(**kw) for loop in loops]
        loops[0].simulate(**kw)
    assert not loops[0]._scan.compiled
    assert sum("does not trace" in r.message for r in caplog.records) == 1
    assert np.array_equal(flights[0].x_bar, flights[1].x_bar)
