"""Structure of the nonlinearities of f and h, detected from the system itself (Section III-A).

For each equation ``f_k`` (and ``h_k``) of a :class:`~lftgym.system.NonlinearSystem` the detector
finds, among the variables ``z = [x; u]``:

* the *nonlinear* variables: those with a second derivative ``d2 f_k / dz_i dz_j`` that is not
  identically zero for some ``j``. Only they enter the monomial library of equation ``k``;
* the *linear-only* variables among them: ``d2 f_k / dz_i^2 == 0`` everywhere, so ``z_i`` has
  degree at most one in every monomial (the UAS body velocity ``v``);
* the *exclusive pairs*: ``d2 f_k / dz_i dz_j == 0`` everywhere, so ``z_i`` and ``z_j`` never
  appear together in one monomial (two components of ``v``).

Method and tolerance
--------------------
Hessians are probed at ``n_points`` scrambled Halton points of the envelope (variables outside
the envelope at their operating-point values), in coordinates scaled by each variable's envelope
width (``max(1, |z0_i|)`` outside it). With ``method="complex-step"`` (default) a complex step
``h = 1e-30`` gives the exact first derivative ``g_i = Im f(z + i h e_i) / h`` and a central
difference of it with the scaled step ``delta = 1e-3`` gives ``H_ij``; a structurally zero entry
is then pure rounding, about ``eps |g| / delta ~ 1e-13`` of the gradient scale. An entry counts
as non-zero when its largest magnitude over the points exceeds ``rtol`` (default ``1e-7``) times
the equation's scale ``max(|g|, |H|)`` over all points. ``method="central"`` (for functions that
do not accept complex input) uses the four-point mixed difference, whose rounding is about
``eps |f| / delta^2 ~ 1e-10``, with default ``rtol = 1e-5``.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from lftgym.envelope import Envelope
from lftgym.errors import ConfigError, EnvelopeError, ShapeError
from lftgym.system import NonlinearSystem

_DEFAULT_RTOL = {"complex-step": 1e-7, "central": 1e-5}
_OVERRIDE_KEYS = ("nonlinear", "linear_only", "exclusive")


@dataclass(frozen=True)
class EquationStructure:
    """Which variables enter one equation nonlinearly, and how.

    Attributes
    ----------
    nonlinear : tuple of str
        Variables with a non-zero second derivative (the library's variables).
    linear_only : tuple of str
        Nonlinear variables of degree at most one in every monomial.
    exclusive : frozenset of frozenset of str
        Pairs of nonlinear variables that never share a monomial.
    """

    nonlinear: tuple[str, ...] = ()
    linear_only: tuple[str, ...] = ()
    exclusive: frozenset[frozenset[str]] = frozenset()

    def library(self, variable_names: Sequence[str], degree: int) -> np.ndarray:
        """Exponents of the admissible monomials of degree 2..``degree``, shape ``(T, len(names))``.

        Monomials are in the nonlinear variables; a linear-only variable has exponent <= 1 and no
        exclusive pair appears together. Rows are sorted by degree, then lexicographically.
        """
        index = {name: i for i, name in enumerate(variable_names)}
        linear = set(self.linear_only)
        rows = []
        for d in range(2, int(degree) + 1):
            for combo in itertools.combinations_with_replacement(self.nonlinear, d):
                names = set(combo)
                if any(combo.count(v) > 1 for v in names & linear):
                    continue
                pairs = itertools.combinations(sorted(names), 2)
                if any(frozenset(pair) in self.exclusive for pair in pairs):
                    continue
                row = np.zeros(len(variable_names), dtype=int)
                for v in combo:
                    row[index[v]] += 1
                rows.append(row)
        if not rows:
            return np.zeros((0, len(variable_names)), dtype=int)
        out = np.array(rows)
        order = np.lexsort(tuple(-out[:, ::-1].T) + (out.sum(axis=1),))
        return out[order]


@dataclass(frozen=True)
class Structure:
    """The structure of every state equation and (nonlinear) output equation of a system.

    Attributes
    ----------
    variable_names : tuple of str
        Names of ``z = [x; u]``.
    states : dict of str to EquationStructure
        One entry per state equation, in state order.
    outputs : dict of str to EquationStructure
        One entry per output equation (empty structures when ``h`` is linear or the identity).
    """

    variable_names: tuple[str, ...]
    states: dict[str, EquationStructure]
    outputs: dict[str, EquationStructure]

    def _table(self, outputs: bool) -> dict[str, EquationStructure]:
        return self.outputs if outputs else self.states

    def library(self, equation: str, degree: int, *, output: bool = False) -> np.ndarray:
        """Monomial exponents of one state (or, with ``output=True``, output) equation.

        See :meth:`EquationStructure.library`.
        """
        table = self._table(output)
        if equation not in table:
            kind = "output" if output else "state"
            raise ConfigError(f"unknown {kind} equation {equation!r}; known: {list(table)}")
        return table[equation].library(self.variable_names, degree)

    def nonlinear_variables(self) -> tuple[str, ...]:
        """Variables that enter some state or output equation nonlinearly, in z order."""
        eqs = list(self.states.values()) + list(self.outputs.values())
        used = set().union(*(set(eq.nonlinear) for eq in eqs))
        return tuple(v for v in self.variable_names if v in used)

    def with_override(self, override: Mapping[str, Mapping[str, object]], *, outputs: bool = False
                      ) -> Structure:
        """A copy with user-given fields replacing detected ones.

        Parameters
        ----------
        override : mapping
            State name (output name with ``outputs=True``), or ``"*"`` for every such equation, to
            a mapping with any of the keys ``"nonlinear"`` (variable names), ``"linear_only"``
            (variable names) and ``"exclusive"`` (pairs of variable names). A given key replaces
            the detected field; ``"*"`` applies first, named equations after it.
        outputs : bool
            Whether the override is about the output equations.
        """
        if not isinstance(override, Mapping):
            raise ConfigError(f"the structure override must be a mapping, got {type(override).__name__}")
        table = dict(self._table(outputs))
        unknown = [k for k in override if k not in table and k != "*"]
        if unknown:
            kind = "output" if outputs else "state"
            raise ConfigError(f"structure override names unknown {kind} equation(s) {unknown}; "
                              f"known: {list(table)} or '*'")
        keys = ["*"] * ("*" in override) + [k for k in override if k != "*"]
        for key in keys:
            fields = self._parse_override(key, override[key])
            for name in (list(table) if key == "*" else [key]):
                table[name] = _canonical(replace(table[name], **fields), self.variable_names)
        if outputs:
            return Structure(self.variable_names, dict(self.states), table)
        return Structure(self.variable_names, table, dict(self.outputs))

    def _parse_override(self, key: str, spec) -> dict:
        if not isinstance(spec, Mapping):
            raise ConfigError(f"override of {key!r} must be a mapping with keys {_OVERRIDE_KEYS}")
        bad_keys = [k for k in spec if k not in _OVERRIDE_KEYS]
        if bad_keys:
            raise ConfigError(f"override of {key!r} has unknown key(s) {bad_keys}; use {_OVERRIDE_KEYS}")
        known = set(self.variable_names)
        fields = {}
        for field in ("nonlinear", "linear_only"):
            if field in spec:
                names = _names(spec[field], f"override {key!r}.{field}")
                _check_known(names, known, f"override {key!r}.{field}")
                fields[field] = tuple(names)
        if "exclusive" in spec:
            pairs = []
            for pair in spec["exclusive"]:
                names = _names(pair, f"override {key!r}.exclusive")
                if len(set(names)) != 2:
                    raise ConfigError(f"override {key!r}.exclusive needs pairs of two distinct "
                                      f"names, got {pair!r}")
                _check_known(names, known, f"override {key!r}.exclusive")
                pairs.append(frozenset(names))
            fields["exclusive"] = frozenset(pairs)
        return fields


def _names(value, label: str) -> list[str]:
    if isinstance(value, str) or not isinstance(value, (Sequence, set, frozenset)):
        raise ConfigError(f"{label} must be a list of variable names, got {value!r}")
    return [str(v) for v in value]


def _check_known(names, known: set[str], label: str) -> None:
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"{label} names unknown variable(s) {unknown}; known: {sorted(known)}")


def _canonical(eq: EquationStructure, variable_names: Sequence[str]) -> EquationStructure:
    """Sort fields in z order; linear-only and exclusive restricted to the nonlinear variables."""
    nl = set(eq.nonlinear)
    return EquationStructure(
        nonlinear=tuple(v for v in variable_names if v in nl),
        linear_only=tuple(v for v in variable_names if v in nl and v in set(eq.linear_only)),
        exclusive=frozenset(p for p in eq.exclusive if p <= nl))


def _hessians(fun, points: np.ndarray, scale: np.ndarray, method: str, delta: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Scaled Hessians ``(P, m, nz, nz)`` and a per-equation magnitude scale ``(m,)``."""
    npts, nz = points.shape
    eye = np.eye(nz) * scale
    dz = delta * eye                                           # real steps, (nz, nz)
    if method == "complex-step":
        h = 1e-30
        base = points[:, None, :] + 1j * h * eye               # (P, nz_i, nz)
        probes = base[:, :, None, None, :] + np.stack([dz, -dz])[None, None]  # (P, i, 2, j, nz)
        try:
            values = np.asarray(fun(probes))
            grad = np.asarray(fun(base)).imag / h               # (P, i, m)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"the system does not accept complex input ({exc}); "
                              "use method='central'") from exc
        if not np.iscomplexobj(values):
            raise ConfigError("the system dropped the imaginary part of a complex input; "
                              "use method='central'")
        d1 = values.imag / h                                   # (P, i, 2, j, m)
        hess = (d1[:, :, 0] - d1[:, :, 1]) / (2.0 * delta)      # (P, i, j, m)
        ref = np.max(np.abs(grad), axis=(0, 1))
    elif method == "central":
        signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=float)
        steps = (signs[:, 0, None, None, None] * dz[:, None, :]
                 + signs[:, 1, None, None, None] * dz[None, :, :])        # (4, i, j, nz)
        values = np.asarray(fun(points[:, None, None, None, :] + steps), dtype=float)  # (P, 4, i, j, m)
        hess = (values[:, 0] - values[:, 1] - values[:, 2] + values[:, 3]) / (4.0 * delta**2)
        ref = np.max(np.abs(np.asarray(fun(points), dtype=float)), axis=0)
    else:
        raise ConfigError(f"unknown method {method!r}; use 'complex-step' or 'central'")
    hess = 0.5 * (hess + np.swapaxes(hess, 1, 2))
    hess = np.moveaxis(hess, -1, 1)                            # (P, m, i, j)
    if not np.all(np.isfinite(hess)):
        raise ShapeError("the system returned NaN or inf while probing its Hessian; "
                         "check the envelope (e.g. a singularity such as theta = +-90 deg)")
    ref = np.maximum(ref, np.max(np.abs(hess), axis=(0, 2, 3)))
    return hess, ref


def _equations(hess: np.ndarray, ref: np.ndarray, rtol: float, names: Sequence[str]
               ) -> list[EquationStructure]:
    peak = np.max(np.abs(hess), axis=0)                         # (m, nz, nz)
    out = []
    for k in range(peak.shape[0]):
        active = peak[k] > rtol * max(ref[k], np.finfo(float).tiny)
        nonlinear = [i for i in range(len(names)) if active[i].any()]
        linear_only = [names[i] for i in nonlinear if not active[i, i]]
        exclusive = frozenset(frozenset((names[i], names[j])) for i, j in
                              itertools.combinations(nonlinear, 2) if not active[i, j])
        out.append(EquationStructure(tuple(names[i] for i in nonlinear), tuple(linear_only), exclusive))
    return out


def detect_structure(system: NonlinearSystem, envelope: Envelope, x0, u0, *, n_points: int = 8,
                     seed: int | None = 0, method: str = "complex-step", rtol: float | None = None,
                     delta: float = 1e-3, override: Mapping[str, Mapping[str, object]] | None = None,
                     output_override: Mapping[str, Mapping[str, object]] | None = None) -> Structure:
    """Detect which variables enter each equation of ``f`` (and ``h``) nonlinearly, and how.

    Parameters
    ----------
    system : NonlinearSystem
    envelope : Envelope
        Box of absolute values of some variables of ``z = [x; u]``; the probe points are drawn
        in it, the other variables stay at their operating-point values.
    x0, u0 : array
        Operating point.
    n_points : int
        Number of probe points (scrambled Halton, seeded).
    seed : int or None
        Seed of the Halton scrambling.
    method : {"complex-step", "central"}
        How second derivatives are computed (see the module docstring).
    rtol : float, optional
        Relative threshold for a non-zero second derivative (default 1e-7 for complex step,
        1e-5 for central differences).
    delta : float
        Real difference step, as a fraction of each variable's scale.
    override, output_override : mapping, optional
        User corrections of the state (output) equations, see :meth:`Structure.with_override`.

    Returns
    -------
    Structure
        The outputs have empty structures when the output map is the identity.
    """
    if method not in _DEFAULT_RTOL:
        raise ConfigError(f"unknown method {method!r}; use 'complex-step' or 'central'")
    if int(n_points) < 1:
        raise ConfigError(f"n_points must be at least 1, got {n_points}")
    rtol = _DEFAULT_RTOL[method] if rtol is None else float(rtol)
    names = system.variable_names
    n = system.n
    z0 = np.concatenate(system.check_point(x0, u0))
    points = operating_points(envelope, names, z0, envelope.halton(int(n_points), seed=seed))
    scale = np.maximum(1.0, np.abs(z0))
    for i, name in enumerate(envelope.names):
        width = envelope.width[i]
        if width > 0:
            scale[names.index(name)] = width
    hess, ref = _hessians(lambda z: system.f(z[..., :n], z[..., n:]), points, scale, method, delta)
    states = dict(zip(system.state_names, _equations(hess, ref, rtol, names)))
    if system.output_is_state:
        outputs = {name: EquationStructure() for name in system.output_names}
    else:
        hess, ref = _hessians(lambda z: system.h(z[..., :n], z[..., n:]), points, scale, method, delta)
        outputs = dict(zip(system.output_names, _equations(hess, ref, rtol, names)))
    structure = Structure(tuple(names), states, outputs)
    if override is not None:
        structure = structure.with_override(override)
    if output_override is not None:
        structure = structure.with_override(output_override, outputs=True)
    return structure


def operating_points(envelope: Envelope, names: Sequence[str], z0: np.ndarray, values: np.ndarray
                     ) -> np.ndarray:
    """Full ``z`` points: envelope variables from ``values`` (absolute), the rest at ``z0``.

    Raises
    ------
    EnvelopeError
        If the envelope names a variable that is not in ``names``.
    """
    unknown = [v for v in envelope.names if v not in names]
    if unknown:
        raise EnvelopeError(f"the envelope names unknown variable(s) {unknown}; the system's "
                            f"variables are {list(names)}")
    values = np.asarray(values, dtype=float)
    points = np.broadcast_to(z0, values.shape[:-1] + (len(names),)).copy()
    points[..., [list(names).index(v) for v in envelope.names]] = values
    return points
