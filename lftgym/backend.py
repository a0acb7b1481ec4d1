"""Array backends of the simulators: numpy (the reference) and JAX (compiled, reverse-mode adjoints).

The physics of the UAS closed loop and of the LPV models is written once, against the array
namespace of its arguments (:func:`array_namespace`): numpy arrays (real or complex: the
complex-step derivatives) run it as batched numpy, JAX arrays (inside ``jax.jit``) run the same
code compiled. JAX runs in double precision (``jax_enable_x64``, set here before anything is
traced), so the two paths agree to rounding.

:func:`jax_module` is the one gate to JAX: it imports it once and returns None where it is not
installed (or ``LFTGYM_BACKEND=numpy`` asks for the reference path), saying so in one log line;
the simulators then run as numpy.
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


@functools.cache
def jax_module() -> ModuleType | None:
    """The ``jax`` module with x64 enabled and the persistent compilation cache set, or None
    (numpy only; logged once).

    The cache keeps compiled loops between processes (a UAS loop compiles in a few seconds, loads
    from the cache in a fraction of one).
    """
    if os.environ.get(BACKEND_VARIABLE, "").strip().lower() == "numpy":
        log.info("%s=numpy: the simulators run as numpy (the compiled path is off)", BACKEND_VARIABLE)
        return None
    try:
        import jax
    except ImportError as exc:
        log.info("JAX is not importable (%s): the simulators run as numpy, without the compiled path", exc)
        return None
    jax.config.update("jax_enable_x64", True)
    folder = os.environ.get(CACHE_VARIABLE, os.path.join(os.path.expanduser("~"), ".cache", "lftgym", "jax"))
    if folder:
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    return jax


def compiled_available() -> bool:
    """Whether the compiled (JAX) path can be used."""
    return jax_module() is not None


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


def set_last(a, index: int, value):
    """``a`` with ``a[..., index] = value``: in place on numpy arrays (the reference path's
    behaviour), functional on JAX arrays."""
    if isinstance(a, np.ndarray):
        a[..., index] = value
        return a
    jnp = array_namespace(a)          # a select, not a scatter: XLA fuses it with its neighbours
    return jnp.where(jnp.arange(a.shape[-1]) == index, jnp.expand_dims(value, -1), a)


def numpy_scan(f, carry, inputs: tuple):
    """The time loop ``carry, out = f(carry, inputs[:, j])`` over axis 1 of ``inputs`` (arrays
    (batch, steps, ...)), as a numpy loop: the reference path. Returns the last carry and the
    outputs stacked along axis 1."""
    steps = inputs[0].shape[1]
    outs = None
    for j in range(steps):
        carry, out = f(carry, tuple(a[:, j] for a in inputs))
        if outs is None:
            outs = tuple(np.empty((o.shape[0], steps) + o.shape[1:], dtype=o.dtype) for o in out)
        for buffer, o in zip(outs, out):
            buffer[:, j] = o
    return carry, outs


def bucket(batch: int) -> int:
    """The batch size a compiled loop runs at: the next power of two (so that a search whose
    batches shrink compiles a few shapes, not one per size)."""
    return 1 << max(int(batch) - 1, 0).bit_length()


def pad_rows(tree, rows: int):
    """Every array of a tuple tree with its first axis padded to ``rows`` by repeating row 0."""
    if isinstance(tree, tuple):
        return tuple(pad_rows(a, rows) for a in tree)
    a = np.asarray(tree)
    extra = rows - a.shape[0]
    return a if extra == 0 else np.concatenate([a, np.repeat(a[:1], extra, axis=0)])


class Scan:
    """The time loop of :func:`numpy_scan`, compiled: one jitted ``jax.lax.scan`` over ``f``.

    Built once (per loop or model: ``f`` is a bound method whose constants are traced in), then
    compiled by JAX once per :func:`bucket` of the batch size and number of steps. Where JAX is
    not available, or ``f`` does not trace (a user model written in plain numpy), it runs
    :func:`numpy_scan` instead, saying so in one log line. Inputs and outputs are numpy arrays.

    Parameters
    ----------
    f : callable
        ``f(carry, inputs_j) -> (carry, outputs_j)``, backend-generic; carry and inputs are tuples
        of arrays with the batch as their first axis.
    name : str
        What ``f`` simulates, for the log line.
    compiled : bool
        False: always the numpy loop.
    """

    def __init__(self, f, *, name: str, compiled: bool = True) -> None:
        self.f, self.name = f, name
        jax = jax_module() if compiled else None
        self._jitted = None if jax is None else jax.jit(self._scan)

    @property
    def compiled(self) -> bool:
        """Whether calls run compiled (False after a failed trace)."""
        return self._jitted is not None

    def _scan(self, carry, inputs):
        jax = jax_module()
        swap = lambda a: jax.numpy.swapaxes(a, 0, 1)  # noqa: E731  (time-major inside the scan)
        carry, outs = jax.lax.scan(self.f, carry, tuple(swap(a) for a in inputs))
        return carry, tuple(swap(o) for o in outs)

    def __call__(self, carry: tuple, inputs: tuple):
        if self._jitted is not None:
            jax = jax_module()
            batch = np.shape(carry[0])[0]
            rows = bucket(batch)
            try:
                result = self._jitted(pad_rows(tuple(carry), rows), pad_rows(tuple(inputs), rows))
            except jax.errors.JAXTypeError as exc:
                log.info("%s does not trace under JAX (%s): it runs as numpy", self.name,
                         str(exc).splitlines()[0])
                self._jitted = None
            else:
                return jax.tree.map(lambda a: np.array(a[:batch]), result)
        with np.errstate(all="ignore"):
            return numpy_scan(self.f, carry, inputs)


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
