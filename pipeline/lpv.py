"""Polynomial LPV form of a PNLSS model by a priority order of factorisation (Section III-B).

Each monomial ``z_bar^alpha`` of the PNLSS model (eq. (6)) is factored as ``z_bar_ind * rest``,
``ind`` the first variable of the priority order present in it, so that
``E^T zeta(z_bar) = E^T Q(z_bar) z_bar`` and ``[Delta A_d(rho)  Delta B_d(rho)] = E^T Q``
(eq. (7)): ``x(k+1) = A(rho) x + B(rho) u`` holds exactly. The scheduling parameters ``rho`` are
the variables left in the remainders, ``rho = W_1 z_bar`` with a selection matrix ``W_1``.

Search for a priority order
---------------------------
A variable is *not* a parameter exactly when it has degree <= 1 in every monomial and is
factored out of each monomial that contains it; no two such variables may share a monomial.
The fewest parameters therefore come from a maximum independent set ``S`` of the graph whose
nodes are the variables of degree <= 1 and whose edges join variables that share a monomial:
``S`` goes first in the order (its internal order is irrelevant). Among those sets, and over the
order of the remaining variables (which decides how monomials without an ``S`` variable are
factored), the search minimises the size of the realised LFT (:func:`pipeline.lft.realize`):
``search="greedy"`` fixes the next variable one position at a time, ``"exhaustive"`` tries every
order of the remaining variables.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from lftgym.errors import ConfigError
from lftgym.polylpv import PolyLPV
from pipeline.lft import realize
from pipeline.pnlss import PolynomialModel

#: Most candidate orders :class:`LPVFactorization` evaluates with ``search="exhaustive"``.
MAX_EXHAUSTIVE = 5040
#: Most maximum independent sets the automatic search considers.
MAX_SETS = 16


def factorize(model: PolynomialModel, order: Sequence[str]) -> tuple[PolyLPV, np.ndarray]:
    """The polynomial LPV system (eq. (7)) of ``model`` for one priority order.

    Parameters
    ----------
    model : PolynomialModel
    order : sequence of str
        Variable names, highest priority first; variables not listed follow in z order.

    Returns
    -------
    lpv : PolyLPV
        Parameters named after the variables left in the coefficients, in z order.
    W1 : array, shape (l, nx + nu)
        Selection matrix with ``rho = W1 z_bar`` (deviation coordinates).
    """
    names = model.variable_names
    rank = _priority(names, order)
    nz = len(names)
    pieces: dict[tuple[int, ...], np.ndarray] = {}
    for row, (exps, coefs) in enumerate(zip(model.exponents, model.coefficients)):
        for alpha, c in zip(exps, coefs):
            ind = min(np.flatnonzero(alpha), key=rank.__getitem__)
            rest = alpha.copy()
            rest[ind] -= 1
            key = tuple(int(e) for e in rest)
            if key not in pieces:
                pieces[key] = np.zeros_like(model.nominal)
            pieces[key][row, ind] += c
    used = np.zeros(nz, dtype=bool)
    for key in pieces:
        used |= np.asarray(key) > 0
    params = np.flatnonzero(used)
    terms = {(0,) * len(params): model.nominal.copy()}
    for key, mat in pieces.items():
        sub = tuple(key[i] for i in params)
        terms[sub] = terms[sub] + mat if sub in terms else mat
    W1 = np.zeros((len(params), nz))
    W1[np.arange(len(params)), params] = 1.0
    return PolyLPV([names[i] for i in params], terms, model.nx, model.nu), W1


def _priority(names: Sequence[str], order: Sequence[str]) -> dict[int, int]:
    if isinstance(order, str):
        raise ConfigError(f"the priority order must be a list of variable names, got the string {order!r}")
    order = list(order)
    unknown = [v for v in order if v not in names]
    if unknown:
        raise ConfigError(f"the priority order names unknown variable(s) {unknown}; known: {list(names)}")
    if len(set(order)) != len(order):
        raise ConfigError(f"the priority order repeats a variable: {order}")
    full = order + [v for v in names if v not in order]
    return {names.index(v): pos for pos, v in enumerate(full)}


def _monomials(model: PolynomialModel) -> np.ndarray:
    rows = [e for e in model.exponents if e.size]
    return np.concatenate(rows) if rows else np.zeros((0, len(model.variable_names)), dtype=int)


def _max_independent_sets(nodes: list[int], edges: set[frozenset[int]]) -> list[tuple[int, ...]]:
    """All maximum independent sets (up to :data:`MAX_SETS`), by branch and bound."""
    best: list[tuple[int, ...]] = []
    best_size = [0]

    def grow(chosen: list[int], rest: list[int]) -> None:
        if len(chosen) + len(rest) < best_size[0]:
            return
        if not rest:
            if len(chosen) > best_size[0]:
                best_size[0] = len(chosen)
                best.clear()
            if len(best) < MAX_SETS:
                best.append(tuple(chosen))
            return
        v, tail = rest[0], rest[1:]
        grow(chosen + [v], [w for w in tail if frozenset((v, w)) not in edges])
        grow(chosen, tail)

    grow([], list(nodes))
    return best


class LPVFactorization:
    """Choose a priority order and build the polynomial LPV model of a PNLSS model (eq. (7)).

    Parameters
    ----------
    order : "auto" or sequence of str
        ``"auto"`` searches (see the module docstring); a list of names is used as given
        (unlisted variables follow in z order).
    search : {"greedy", "exhaustive"}
        How the automatic search orders the variables after the independent set.
    realize_options : mapping, optional
        Keyword arguments of :func:`pipeline.lft.realize` used to score orders (default
        ``{"local_passes": 0}``: letter orders only, no local search, for speed).

    Attributes
    ----------
    lpv_ : PolyLPV
        The LPV model in deviation coordinates; ``param_names`` are z variable names.
    scheduling_matrix_ : array, shape (l, nx + nu)
        ``W_1`` with ``rho = W_1 z_bar`` (eq. (10)).
    order_ : tuple of str
        The full priority order used.
    lft_size_ : int or None
        Delta size of the chosen order's realisation under ``realize_options`` (None when the
        order was given); :func:`pipeline.lft.realize` with its defaults may find a smaller one.
    candidates_ : list of (order, n_params, lft_size)
        Every order the search scored.

    References
    ----------
    Sinha, Muniraj, Farhood, Section III-B, eq. (7).
    """

    def __init__(self, *, order: str | Sequence[str] = "auto", search: str = "greedy",
                 realize_options: dict | None = None) -> None:
        self.order = order
        self.search = search
        self.realize_options = realize_options

    def fit(self, model: PolynomialModel) -> LPVFactorization:
        """Factor ``model``; with ``order="auto"`` search for the best priority order first."""
        if self.search not in ("greedy", "exhaustive"):
            raise ConfigError(f"search must be 'greedy' or 'exhaustive', got {self.search!r}")
        names = model.variable_names
        self.candidates_ = []
        if isinstance(self.order, str) and self.order == "auto":
            order = self._search(model)
        else:
            rank = _priority(names, self.order)
            order = tuple(sorted(names, key=lambda v: rank[names.index(v)]))
            self.lft_size_ = None
        self.order_ = tuple(order)
        self.lpv_, self.scheduling_matrix_ = factorize(model, self.order_)
        return self

    def _score(self, model: PolynomialModel, order: tuple[str, ...]) -> tuple[int, int]:
        for seen, n_params, size in self.candidates_:
            if seen == order:
                return n_params, size
        lpv, _ = factorize(model, order)
        options = {"local_passes": 0} if self.realize_options is None else dict(self.realize_options)
        size = realize(lpv, **options).size
        self.candidates_.append((order, lpv.n_params, size))
        return lpv.n_params, size

    def _search(self, model: PolynomialModel) -> tuple[str, ...]:
        names = model.variable_names
        mons = _monomials(model)
        present = [i for i in range(len(names)) if mons.size and np.any(mons[:, i] > 0)]
        linear = [i for i in present if np.max(mons[:, i]) <= 1]
        edges = {frozenset((i, j)) for i, j in itertools.combinations(linear, 2)
                 if np.any((mons[:, i] > 0) & (mons[:, j] > 0))}
        best = None
        for indep in _max_independent_sets(linear, edges):
            head = [names[i] for i in indep]
            rest = [names[i] for i in present if i not in indep]
            tail = [v for v in names if v not in head and v not in rest]
            if self.search == "exhaustive":
                n_orders = math.factorial(len(rest))
                if n_orders > MAX_EXHAUSTIVE:
                    raise ConfigError(f"exhaustive search would try {n_orders} orders of {rest}; "
                                      "use search='greedy' or give the order")
                cands = [tuple(head) + p + tuple(tail) for p in itertools.permutations(rest)]
                scored = [(self._score(model, c), c) for c in cands]
                result = min(scored, key=lambda t: t[0])
            else:
                result = self._greedy(model, head, rest, tail)
            if best is None or result[0] < best[0]:
                best = result
        if best is None:                                  # a linear model: nothing to factor
            self.lft_size_ = 0
            return tuple(names)
        self.lft_size_ = best[0][1]
        return best[1]

    def _greedy(self, model, head, rest, tail):
        fixed = list(head)
        remaining = list(rest)
        result = None
        while remaining:
            options = []
            for v in remaining:
                others = [w for w in remaining if w != v]
                order = tuple(fixed + [v] + others + tail)
                options.append((self._score(model, order), order, v))
            score, order, v = min(options, key=lambda t: t[0])
            result = (score, order)
            fixed.append(v)
            remaining.remove(v)
            if len(remaining) == 1:
                break
        if result is None:
            order = tuple(fixed + tail)
            result = (self._score(model, order), order)
        return result
