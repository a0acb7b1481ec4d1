"""Array backends of the simulators: numpy (the reference) and JAX (compiled, reverse-mode adjoints).

The physics of the UAS closed loop and of the LPV models is written once, against the array
namespace of its arguments (:func:`array_namespace`): numpy arrays (real or complex: the
complex-step derivatives) run it as batched numpy, JAX arrays (inside ``jax.jit``) run the same
code compiled. JAX runs in double precision (``jax_enable_x64``, set here before anything is
traced), so the two paths agree to rounding.

:func:`jax_module` is the one gate to JAX: it imports it once and returns None where it is not
installed, saying so in one log line; :func:`use_compiled` says whether a simulator built now runs
compiled (not where ``LFTGYM_BACKEND=numpy`` asks for the reference path); else it runs as numpy.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from types import ModuleType

import numpy as np

log = logging.getLogger(__name__)

#: environment variable that forces the numpy reference path (``LFTGYM_BACKEND=numpy``)
BACKEND_VARIABLE = "LFTGYM_BACKEND"


#: environment variable naming the folder of JAX's persistent compilation cache (default
#: ``~/.cache/lftgym/jax``; ``LFTGYM_JAX_CACHE=`` (empty) turns the cache off)
CACHE_VARIABLE = "LFTGYM_JAX_CACHE"

#: XLA's CPU compiler options for every compiled loop: its legacy loop emitters compile the UAS
#: loops in about half the time of the default (new) fusion emitters and run them as fast
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: while loops that touch fewer bytes are compiled by XLA's CPU backend as one native function
#: instead of one runtime dispatch per kernel and sample (its default is 1 kB); a row's time loop
#: (:class:`Scan`) touches about 0.2 MB per 256 samples, so this covers horizons of 30 000
#: samples per call; on the UAS loops the native loop is 2-5 times faster per sample
SMALL_LOOP_BYTES = 32 * 2**20
_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"


def _set_xla_flags() -> None:
    """Add the small-loop option to ``XLA_FLAGS`` (read by XLA when its CPU backend starts), unless
    the user set backend options of their own; one log line where it cannot take effect."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_backend_extra_options" in flags:
        log.info("XLA_FLAGS sets --xla_backend_extra_options: the compiled loops keep those options "
                 "(without %s=%d they run slower at small batches)", _SMALL_LOOP_OPTION, SMALL_LOOP_BYTES)
        return
    if "jax" in sys.modules:
        from jax._src import xla_bridge
        if xla_bridge.backends_are_initialized():
            log.info("JAX started before lftgym configured it: the compiled loops run without %s "
                     "(slower at small batches)", _SMALL_LOOP_OPTION)
            return
    os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={_SMALL_LOOP_OPTION}={SMALL_LOOP_BYTES}".strip()


@functools.cache
def jax_module() -> ModuleType | None:
    """The ``jax`` module with x64 enabled, XLA's CPU options set and the persistent compilation
    cache set, or None where JAX is not installed (logged once).

    The cache keeps compiled loops between processes (a UAS loop compiles in about a second, loads
    from the cache in a fraction of one).
    """
    try:
        import jax
    except ImportError as exc:
        log.info("JAX is not importable (%s): the simulators run as numpy, without the compiled path", exc)
        return None
    _set_xla_flags()
    jax.config.update("jax_enable_x64", True)
    folder = os.environ.get(CACHE_VARIABLE, os.path.join(os.path.expanduser("~"), ".cache", "lftgym", "jax"))
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    return jax


def compiled_available() -> bool:
    """Whether the compiled (JAX) path can be used (JAX is installed)."""
    return jax_module() is not None


def use_compiled(compiled: bool = True) -> bool:
    """Whether a simulator built now with ``compiled`` runs compiled: JAX is installed and
    ``LFTGYM_BACKEND=numpy`` does not ask for the reference path (read at each build; logged
    once)."""
    if not compiled:
        return False
    if os.environ.get(BACKEND_VARIABLE, "").strip().lower() == "numpy":
        _log_numpy_forced()
        return False
    return compiled_available()


@functools.cache
def _log_numpy_forced() -> None:
    log.info("%s=numpy: the simulators run as numpy (the compiled path is off)", BACKEND_VARIABLE)


def array_namespace(*arrays) -> ModuleType:
    """``jax.numpy`` if any argument is a JAX array (or tracer), else ``numpy``.

    Cheap on the numpy path: JAX is only looked at when it has been imported already.
    """
    jax = sys.modules.get("jax")
    if jax is not None:
        for a in arrays:
            if isinstance(a, jax.Array):
                return jax.numpy
    return np


#: the most operands XLA's CPU compiler fuses into one concatenate (more: one kernel per operand)
_FUSED_CONCATENATE = 8


def stack_last(columns) -> np.ndarray:
    """``stack(columns, axis=-1)`` of same-shaped arrays, in a form XLA compiles to one kernel.

    On numpy arrays ``np.stack``. On JAX arrays, XLA's CPU compiler leaves a concatenate of more
    than :data:`_FUSED_CONCATENATE` operands unfused (each operand then runs as a kernel of its
    own): groups of at most that many are stacked, zero-padded to the full width and summed
    (exact: ``x + 0 = x``), which fuses.
    """
    xp = array_namespace(*columns)
    n, step = len(columns), _FUSED_CONCATENATE
    if xp is np or n <= step:
        return xp.stack(columns, axis=-1)
    lead = ((0, 0),) * columns[0].ndim
    return sum(xp.pad(xp.stack(columns[i:i + step], axis=-1), lead + ((i, max(n - i - step, 0)),))
               for i in range(0, n, step))


def set_last(a, index: int, value):
    """``a`` with ``a[..., index] = value``: in place on numpy arrays (the reference path's
    behaviour), functional on JAX arrays."""
    if isinstance(a, np.ndarray):
        a[..., index] = value
        return a
    jnp = array_namespace(a)          # a select, not a scatter: XLA fuses it with its neighbours
    return jnp.where(jnp.arange(a.shape[-1]) == index, jnp.expand_dims(value, -1), a)


def numpy_scan(f, carry, inputs: tuple, *, reverse: bool = False):
    """The time loop ``carry, out = f(carry, inputs[:, j])`` over axis 1 of ``inputs`` (arrays
    (batch, steps, ...)), as a numpy loop (``reverse``: from the last sample to the first): the
    reference path. Returns the last carry and the outputs stacked along axis 1."""
    steps = inputs[0].shape[1]
    outs = None
    for j in (range(steps - 1, -1, -1) if reverse else range(steps)):
        carry, out = f(carry, tuple(a[:, j] for a in inputs))
        if outs is None:
            outs = tuple(np.empty((o.shape[0], steps) + o.shape[1:], dtype=o.dtype) for o in out)
        for buffer, o in zip(outs, out):
            buffer[:, j] = o
    return carry, outs


def bucket(size: int, base: int = 2, smallest: int = 1) -> int:
    """The size a compiled loop is built for: the next power of ``base``, at least ``smallest`` (so
    that calls of many sizes share a few compiled shapes)."""
    size, shape = max(int(size), smallest), 1
    while shape < size:
        shape *= base
    return shape


#: the shortest time axis a loop is compiled for (shorter segments share it: the number of
#: samples run is an argument of the compiled loop, not part of its shape)
MIN_STEPS = 32
#: batch sizes share compiled loops up to the next power of this (padded rows are not computed)
ROWS_BASE = 4


def pad_to(tree, rows: int, steps: int | None = None):
    """Every array of a tuple tree padded with zeros to ``rows`` on its first axis and, with
    ``steps``, to ``steps`` on its second (the compiled loops never read the padding)."""
    if isinstance(tree, tuple):
        return tuple(pad_to(a, rows, steps) for a in tree)
    a = np.asarray(tree)
    shape = (rows,) + a.shape[1:]
    if steps is not None and a.ndim > 1:
        shape = shape[:1] + (steps,) + shape[2:]
    if shape == a.shape:
        return a
    out = np.zeros(shape, a.dtype)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


class Scan:
    """The time loop of :func:`numpy_scan`, compiled: one jitted loop over the rows, each row's
    time loop a ``jax.lax.fori_loop`` over ``f`` at batch 1.

    Row by row because XLA's CPU compiler turns ``f`` at batch 1 into straight-line code that
    shares every common subexpression between the state's components, while at a larger batch
    its fused kernels recompute them for each component: per row and sample, batch 1 is the
    fastest (``benchmarks/bench_falsification.py``). Built once (per loop or model: ``f`` is a
    bound method whose constants are traced in), then compiled by JAX once per :func:`bucket` of
    the batch size (powers of :data:`ROWS_BASE`) and of the number of steps (powers of two, at
    least :data:`MIN_STEPS`); the numbers of rows and steps run are arguments of the compiled
    loop, so the padding costs memory, not time. Where JAX is not available, or ``f`` does not
    trace (a user model written in plain numpy), it runs :func:`numpy_scan` instead, saying so in
    one log line. Inputs and outputs are numpy arrays.

    Parameters
    ----------
    f : callable
        ``f(carry, inputs_j) -> (carry, outputs_j)``, backend-generic; carry and inputs are tuples
        of arrays with the batch as their first axis.
    name : str
        What ``f`` simulates, for the log line.
    compiled : bool
        False: always the numpy loop (so also where :func:`use_compiled` says no).
    reverse : bool
        Run from the last sample to the first (an adjoint's recursion).
    """

    def __init__(self, f, *, name: str, compiled: bool = True, reverse: bool = False) -> None:
        self.f, self.name, self.reverse = f, name, reverse
        self._jitted = (jax_module().jit(self._loop, compiler_options=COMPILER_OPTIONS)
                        if use_compiled(compiled) else None)

    @property
    def compiled(self) -> bool:
        """Whether calls run compiled (False after a failed trace)."""
        return self._jitted is not None

    def _loop(self, carry, inputs, steps, rows):
        jax = jax_module()
        lax, jnp = jax.lax, jax.numpy
        length = inputs[0].shape[1]
        spec = jax.eval_shape(self.f, tuple(c[:1] for c in carry), tuple(a[:1, 0] for a in inputs))[1]

        def one_row(r, state):
            carry, outs = state
            row_carry = tuple(lax.dynamic_slice_in_dim(c, r, 1) for c in carry)
            series = tuple(lax.dynamic_index_in_dim(a, r, keepdims=False) for a in inputs)  # (length, ...)

            def sample(i, state):
                c, o = state
                j = steps - 1 - i if self.reverse else i
                c, out = self.f(c, tuple(lax.dynamic_slice_in_dim(a, j, 1) for a in series))
                return c, tuple(lax.dynamic_update_slice_in_dim(b, x, j, 0) for b, x in zip(o, out))

            row_outs = tuple(jnp.zeros((length,) + s.shape[1:], s.dtype) for s in spec)
            row_carry, row_outs = lax.fori_loop(0, steps, sample, (row_carry, row_outs))
            return (tuple(lax.dynamic_update_slice_in_dim(c, x, r, 0) for c, x in zip(carry, row_carry)),
                    tuple(lax.dynamic_update_index_in_dim(b, x, r, 0) for b, x in zip(outs, row_outs)))

        outs = tuple(jnp.zeros((carry[0].shape[0], length) + s.shape[1:], s.dtype) for s in spec)
        return lax.fori_loop(0, rows, one_row, (tuple(carry), outs))

    def _arguments(self, carry: tuple, inputs: tuple) -> tuple:
        """The compiled loop's arguments: carry and inputs padded to their buckets, the counts."""
        batch, steps = np.shape(inputs[0])[:2]
        rows = bucket(batch, ROWS_BASE)
        return (pad_to(tuple(carry), rows), pad_to(tuple(inputs), rows, bucket(steps, 2, MIN_STEPS)),
                np.int64(steps), np.int64(batch))

    def lower(self, carry: tuple, inputs: tuple):
        """The compiled loop for these arguments' buckets, lowered (``jax.stages.Lowered``: its
        ``compile()``, ``as_text()``), e.g. to time its compilation."""
        return self._jitted.lower(*self._arguments(carry, inputs))

    def __call__(self, carry: tuple, inputs: tuple):
        if self._jitted is not None:
            jax = jax_module()
            batch, steps = np.shape(inputs[0])[:2]
            try:
                carry_out, outs = self._jitted(*self._arguments(carry, inputs))
            except jax.errors.JAXTypeError as exc:
                log.info("%s does not trace under JAX (%s): it runs as numpy", self.name,
                         str(exc).splitlines()[0])
                self._jitted = None
            else:
                return (tuple(np.array(np.asarray(c)[:batch]) for c in carry_out),   # slices on the host
                        tuple(np.array(np.asarray(o)[:batch, :steps]) for o in outs))
        with np.errstate(all="ignore"):
            return numpy_scan(self.f, carry, inputs, reverse=self.reverse)


def traceable(fn, name: str):
    """``fn(*arrays)`` (arrays (rows, n_i) -> (rows, n_out)) in a form the compiled path can trace.

    ``fn`` itself where it traces under JAX (backend-generic code); else, for a function written
    in plain numpy, a host callback (``jax.pure_callback``) whose vector-Jacobian product is taken
    by complex step (``fn`` must then be complex-step safe, as the numpy adjoints already require),
    saying so in one log line. On numpy arguments ``fn`` is called directly either way.
    """
    jax = jax_module()
    if jax is None:
        return fn
    state = {"checked": False, "host": None}

    def call(*args):
        if array_namespace(*args) is np:
            return fn(*args)
        if not state["checked"]:
            state["checked"] = True
            try:
                jax.eval_shape(fn, *(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in args))
            except jax.errors.JAXTypeError as exc:
                log.info("%s is plain numpy (%s): the compiled loop calls it on the host, with its "
                         "adjoint by complex step", name, str(exc).splitlines()[0])
                state["host"] = host_callback(fn)
        return fn(*args) if state["host"] is None else state["host"](*args)

    return call


def host_callback(fn):
    """A numpy function of row-batched 2-D arrays as a JAX function (``jax.pure_callback``), with
    its VJP from complex-step Jacobians (exact to rounding for complex-step-safe ``fn``)."""
    jax = jax_module()
    jnp = jax.numpy
    step = 1e-30

    def host_value(*args):
        return np.asarray(fn(*(np.asarray(a) for a in args)), dtype=float)

    def host_vjp(*args):
        *args, cot = (np.asarray(a) for a in args)
        sizes = [a.shape[-1] for a in args]
        z = np.concatenate(args, axis=-1)
        rows, n = z.shape
        probe = (z[:, None, :] + 1j * step * np.eye(n)).reshape(rows * n, n)
        parts = np.split(probe, np.cumsum(sizes)[:-1], axis=-1)
        jac = np.asarray(fn(*parts)).imag.reshape(rows, n, -1) / step
        grad = np.einsum("rio,ro->ri", jac, cot)
        return tuple(np.split(grad, np.cumsum(sizes)[:-1], axis=-1))

    def out_spec(args):
        zeros = [np.zeros(a.shape) for a in args]
        return jax.ShapeDtypeStruct(np.shape(fn(*zeros)), jnp.float64)

    @jax.custom_vjp
    def call(*args):
        return jax.pure_callback(host_value, out_spec(args), *args, vmap_method="sequential")

    def forward(*args):
        return call(*args), args

    def backward(args, cot):
        specs = tuple(jax.ShapeDtypeStruct(a.shape, jnp.float64) for a in args)
        return jax.pure_callback(host_vjp, specs, *args, cot, vmap_method="sequential")

    call.defvjp(forward, backward)
    return call
