"""A structure-exploiting primal-dual interior-point method for the gridded IQC SDP (solver ``"IPM"``).

The grid problem of :mod:`pipeline.iqc.frequency` is ``min gamma^2`` subject to, at every grid
frequency ``w_k``, ``Lambda_k(x) = Phi_k^* Q0 Phi_k + sum_i Y_ki^* M_i(x) Y_ki - gamma^2 Y_kd^* Y_kd
< 0`` with ``Y_ki = F_i Phi_k`` (complex ``nz_i x nU``) and the multipliers ``M_i(x)`` affine in the
decision vector ``x``, plus the multipliers' own small LMIs and linear inequalities: an SDP
``min c'x`` s.t. ``S_j = B_j + A_j(x) >= 0`` for every block j. A general solver sees each
``Lambda_k`` as a dense cone whose constraint matrix couples every entry to every variable.
Here the Schur complement of the HKM direction (Helmberg, Rendl, Vanderbei and Wolkowicz 1996;
Kojima, Shindoh and Hara 1997), ``H_ab = sum_k Re tr(A_a S^-1 A_b Z)``, is assembled through the
low-rank structure ``A_a = Y^* M_a Y``:

``H_ab = Re tr(M_a U M_b V)``,  ``U = Y S^-1 Y^*``,  ``V = Y Z Y^*``,

so that for two terms ``i, j`` the block is ``H_ij = J_i' K_ij J_j`` with
``K_ij[(p,q),(r,s)] = sum_k Re(U_ij[q,r] conj(V_ij[p,s]))``, one real matrix product of the
stacked ``[Re U_ij; Im U_ij]`` and ``[Re V_ij; Im V_ij]`` per pair of terms (``J_i`` maps x to
the entries of ``M_i``). Sub-blocks of a term whose maps are proportional (the D and the G of a
D-G scaling each appear twice) form one class, and the product is taken per pair of classes
with their placements stacked along the frequency axis, which shrinks ``K`` fourfold for a D-G
scaling (:func:`_classes`, :func:`_stacked`). A Newton step costs a few products per pair of
classes, linear in the number of frequencies and independent of the plant's state dimension.
Infeasible start and Mehrotra's predictor-corrector (as in SDPT3, Toh, Todd and Tutuncu 1999); a
grid problem whose primal residual does not vanish is reported as infeasible. Across the rounds of
a grid refinement the frequency-free part of the problem is built once (:class:`GridTemplate`)
and each round starts from a well-centred iterate of the last (:meth:`Iterate.extended`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from pipeline.iqc.kyp import Augmented
from pipeline.iqc.parametrisation import Parametrisation, symmetrised


@dataclass
class _Class:
    """The sub-blocks ``M[I, J] = s X`` (``size`` rows each) of a term that share one map ``vec X = J x``.

    ``placements`` lists ``(I, J, s)``; ``J`` is restricted to the columns ``cols`` of x.
    """

    size: int
    placements: list[tuple[int, int, float]]
    J: sp.csr_matrix
    cols: np.ndarray


@dataclass
class _Term:
    """``Y^* M Y`` with ``vec M = J x`` (row-major entries); ``J`` restricted to the columns ``cols``.

    ``classes`` split M into sub-blocks with proportional maps (:func:`_classes`).
    """

    Y: np.ndarray         # (K, nz, n)
    J: sp.csr_matrix      # (nz * nz, len(cols))
    cols: np.ndarray
    classes: list[_Class]

    @property
    def nz(self) -> int:
        return self.Y.shape[1]


def _term(Y: np.ndarray, J: sp.csr_matrix) -> _Term:
    cols = np.unique(J.indices)
    J = J[:, cols].tocsr()
    return _Term(Y, J, cols, _classes(J, Y.shape[1], cols))


def _classes(J: sp.csr_matrix, nz: int, cols: np.ndarray, max_blocks: int = 8,
             overhead: int = 256) -> list[_Class]:
    """The split of ``M`` (``nz x nz``, ``vec M = J x``) into square blocks with the fewest distinct maps.

    Cost of a split: the area of its distinct maps plus ``overhead`` entries per class (the
    Python work of a pair of classes). A D-G scaling ``[[h D, G], [G', -D / h]]`` gives two classes
    (D and G, two placements each): the Schur complement then forms two ``(nz/2)^2``-row maps
    instead of one ``nz^2``-row map.
    """
    index = np.arange(nz * nz).reshape(nz, nz)
    best = None
    for n_blocks in range(1, max_blocks + 1):
        if nz % n_blocks:
            continue
        b = nz // n_blocks
        found: list[_Class] = []
        for I in range(n_blocks):
            for K in range(n_blocks):
                sub = _canonical(J[index[I * b:(I + 1) * b, K * b:(K + 1) * b].reshape(-1)])
                if sub.nnz == 0:
                    continue
                for c in found:
                    s = _proportion(sub, c.J)
                    if s is not None:
                        c.placements.append((I, K, s))
                        break
                else:
                    found.append(_Class(b, [(I, K, 1.0)], sub, cols))
        cost = len(found) * (b * b + overhead)
        if best is None or cost < best[0]:
            best = (cost, found)
    out = []
    for c in best[1]:
        used = np.unique(c.J.indices)
        out.append(_Class(c.size, c.placements, c.J[:, used].tocsr(), c.cols[used]))
    return out


def _canonical(A: sp.csr_matrix) -> sp.csr_matrix:
    A = sp.csr_matrix(A)
    A.eliminate_zeros()
    A.sort_indices()
    return A


def _proportion(A: sp.csr_matrix, B: sp.csr_matrix) -> float | None:
    """``s`` with ``A = s B`` (same sparsity pattern, canonical CSR), else None."""
    if A.nnz != B.nnz or not (np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)):
        return None
    ratio = A.data / B.data
    return float(ratio[0]) if np.allclose(ratio, ratio[0], rtol=1e-12, atol=0.0) else None


def _herm(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + np.conj(np.swapaxes(A, -1, -2)))


def _sandwich(Y: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``Y_k^* M Y_k`` for every k."""
    return np.conj(np.swapaxes(Y, 1, 2)) @ (M @ Y)


class _Block:
    """LMIs ``S_k = base_k + sign sum_i Y_ki^* M_i(x) Y_ki >= 0``, k = 1..K, all of one size."""

    def __init__(self, base: np.ndarray, sign: float, terms: list[_Term]) -> None:
        self.base, self.sign, self.terms = _herm(base), sign, terms
        self.Yall = np.concatenate([t.Y for t in terms], axis=1)
        self.Yall_h = np.conj(np.swapaxes(self.Yall, 1, 2))
        edges = np.cumsum([0] + [t.nz for t in terms])
        self.slices = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
        self._Yh_stacked = [self.Yall_h[:, :, sl].reshape(-1, t.nz) for t, sl in zip(terms, self.slices)]

    @property
    def nu(self) -> int:
        return self.base.shape[0] * self.base.shape[1]

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``A(x) = sign sum_i Y^* M_i(x) Y`` (no base): one product with the stacked ``M_i Y_i``."""
        MY = np.concatenate([(t.J @ x[t.cols]).reshape(t.nz, t.nz) @ t.Y for t in self.terms], axis=1)
        return self.sign * (self.Yall_h @ MY)

    def adjoint(self, R: np.ndarray, n_var: int) -> np.ndarray:
        """``A*(R)_a = sum_k Re tr(A_a R_k)``; ``sum_k Y_k R_k Y_k^*`` per term as one product."""
        out = np.zeros(n_var)
        YR = self.Yall @ R
        for t, sl, Yh in zip(self.terms, self.slices, self._Yh_stacked):
            W = (np.swapaxes(YR[:, sl], 0, 1).reshape(t.nz, -1) @ Yh).real
            out[t.cols] += self.sign * (t.J.T @ (0.5 * (W + W.T)).reshape(-1))
        return out

    def schur(self, Sinv: np.ndarray, Z: np.ndarray, H: np.ndarray) -> None:
        """Add ``sum_k Re tr(A_a S^-1 A_b Z)`` to H (module docstring), one product per pair of classes."""
        U = self.Yall @ Sinv @ self.Yall_h
        V = self.Yall @ Z @ self.Yall_h
        parts = [(sl.start, c) for sl, t in zip(self.slices, self.terms) for c in t.classes]
        for a, (oa, ca) in enumerate(parts):
            for ob, cb in parts[:a + 1]:
                Hab = _pair(*_stacked(U, V, oa, ca, ob, cb), ca, cb)
                if cb is ca:
                    H[np.ix_(ca.cols, ca.cols)] += 0.5 * (Hab + Hab.T)
                else:
                    H[np.ix_(ca.cols, cb.cols)] += Hab
                    H[np.ix_(cb.cols, ca.cols)] += Hab.T


def _stacked(U: np.ndarray, V: np.ndarray, oa: int, ca: _Class, ob: int, cb: _Class):
    """``s t U[J, K]`` and ``V[I, L]`` over the placements ``(I, J, s)`` of ca and ``(K, L, t)`` of cb.

    With ``A_a = sum s Y_I^* E_a Y_J``: ``tr(A_a S^-1 A_b Z) = sum s t tr(E_a U_JK E_b V_LI)``,
    the form :func:`_pair` sums over its first axis.
    """
    def rows(o, c, I):
        return slice(o + I * c.size, o + (I + 1) * c.size)

    Us, Vs = [], []
    for I, J, s in ca.placements:
        for K, L, t in cb.placements:
            Us.append(s * t * U[:, rows(oa, ca, J), rows(ob, cb, K)])
            Vs.append(V[:, rows(oa, ca, I), rows(ob, cb, L)])
    return np.concatenate(Us), np.concatenate(Vs)


def _pair(Uij: np.ndarray, Vij: np.ndarray, ti: _Class, tj: _Class, chunk_bytes: float = 64e6) -> np.ndarray:
    """``J_i' K_ij J_j`` with ``K[(p,q),(r,s)] = sum_k Re(U[q,r] conj(V[p,s]))``.

    ``K`` is formed a few rows p at a time (at most ``chunk_bytes`` each), so that a large block
    (``nz = 80``: K has 41 M entries) needs no more memory than a small one.
    """
    K, ni, nj = Uij.shape
    XU = np.concatenate([Uij.real, Uij.imag], axis=0).reshape(2 * K, ni * nj)
    XV = np.concatenate([Vij.real, Vij.imag], axis=0).reshape(2 * K, ni, nj)
    rows = max(1, int(chunk_bytes // (8 * ni * nj * nj)))
    left = np.zeros((len(ti.cols), nj * nj))
    Jt = ti.J.T.tocsc()                                             # (n_i, ni^2), columns (p, q)
    for p0 in range(0, ni, rows):
        p1 = min(ni, p0 + rows)
        Zm = XU.T @ XV[:, p0:p1].reshape(2 * K, -1)                 # [(q,r), (p,s)] for p in chunk
        Kc = Zm.reshape(ni, nj, p1 - p0, nj).transpose(2, 0, 1, 3).reshape((p1 - p0) * ni, nj * nj)
        left += Jt[:, p0 * ni:p1 * ni] @ Kc
    return (tj.J.T @ left.T).T


def _inverse_factor(S: np.ndarray) -> np.ndarray:
    """``L^-1`` for the Cholesky factors ``S_k = L_k L_k^*``."""
    return np.linalg.inv(np.linalg.cholesky(S))


def _max_step(Li: np.ndarray, dS: np.ndarray) -> float:
    """Largest ``alpha`` with ``S + alpha dS >= 0`` for every block k, from ``Li = L^-1`` of S."""
    lam = np.linalg.eigvalsh(_herm(Li @ dS @ np.conj(np.swapaxes(Li, 1, 2)))).min()
    return np.inf if lam >= 0 else -1.0 / lam


def _positive_update(S: list[np.ndarray], dS: list[np.ndarray], alpha: float):
    """``S + alpha dS``, alpha shrunk until every block has a Cholesky factor (rounding near the boundary)."""
    for _ in range(30):
        new = [_herm(Si + alpha * d) for Si, d in zip(S, dS)]
        try:
            for Si in new:
                np.linalg.cholesky(Si)
            return new, alpha
        except np.linalg.LinAlgError:
            alpha *= 0.8
    return S, 0.0


def _ratio(v: np.ndarray, dv: np.ndarray) -> float:
    """Largest ``alpha`` with ``v + alpha dv >= 0`` (``v > 0``)."""
    neg = dv < 0
    return float(np.min(-v[neg] / dv[neg])) if np.any(neg) else np.inf


@dataclass
class IPMResult:
    """Outcome of :func:`solve_grid`: ``status`` is "optimal", "infeasible" or "stalled"; points to restart from."""

    status: str
    x: np.ndarray | None
    gamma2: float | None
    iterations: int
    seconds: float
    message: str = ""
    restart: Iterate | None = None
    last: Iterate | None = None


@dataclass
class Iterate:
    """A primal-dual point of a grid problem: ``x``, the slacks ``S``, ``s`` and duals ``Z``, ``z``."""

    x: np.ndarray
    S: list[np.ndarray]
    Z: list[np.ndarray]
    s: np.ndarray
    z: np.ndarray

    def extended(self, problem: GridProblem) -> Iterate:
        """This point (of a grid whose frequencies lead ``problem``'s) with the new frequencies added.

        The new blocks of ``-Lambda`` get the slack ``S_k = B_k + A_k(x) + t_k I``, shifted to have
        smallest eigenvalue ``sqrt(mu)`` (``mu`` the point's complementarity), and the centred dual
        ``Z_k = mu S_k^-1``: the primal residual sits on the new frequencies only.
        """
        b = problem.blocks[0]
        k_old = self.S[0].shape[0]
        mu = (sum(np.einsum("kij,kji->", S, Z).real for S, Z in zip(self.S, self.Z)) + self.s @ self.z) \
            / (sum(S.shape[0] * S.shape[1] for S in self.S) + len(self.s))
        M = _herm((b.base + b.apply(self.x))[k_old:])
        shift = np.sqrt(mu) - np.minimum(np.linalg.eigvalsh(M).min(axis=1), 0.0)
        S_new = M + shift[:, None, None] * np.eye(M.shape[1])
        Z_new = mu * np.linalg.inv(S_new)
        return Iterate(self.x, [np.concatenate([self.S[0], S_new]), *self.S[1:]],
                       [np.concatenate([self.Z[0], _herm(Z_new)]), *self.Z[1:]], self.s, self.z)


STACKED = "ipm_stack"
"""Attribute of a cvxpy PSD constraint ``Y_k' M Y_k >= 0`` that is one of a family sharing ``M``:
``(key, Y, M)`` with ``Y`` of shape ``(K, m, n)`` holding every member's ``Y_k``. The IPM imposes
the family as one block of K LMIs (its Schur complement then costs one product per pair of
classes, as a frequency grid does, instead of one dense update per LMI); the cvxpy routes see the
constraints themselves. :mod:`pipeline.iqc.coupled` tags its vertex LMIs so."""


class GridTemplate:
    """The frequency-free part of the gridded IQC SDP, built once for every grid of a refinement.

    The affine maps of the multipliers (from cvxpy, the slow part of assembling), their split into
    classes (:func:`_classes`), the multipliers' own LMIs and inequalities and the objective do
    not depend on the frequencies; :meth:`problem` adds the responses of one grid.
    Decision vector: the multipliers' reduced coordinates (:class:`Parametrisation`), then gamma2.
    """

    def __init__(self, aug: Augmented, terms, constraints, eps: float) -> None:
        self.par = par = Parametrisation(_variables(terms, constraints))
        self.n_var = n = par.size + 1
        self.eps, self.nU = eps, aug.sig.nU
        self.Fy, Fd = aug.perf()
        self.terms = []                                     # (F, offset of M, the term without Y)
        for F, M in terms:
            nz = F.shape[0]
            J, off = symmetrised(*par.affine(M, n), nz)
            self.terms.append((F, off.reshape(nz, nz), _term(np.zeros((0, nz, 0)), J)))
        nd = Fd.shape[0]
        Jg = sp.csr_matrix((-np.eye(nd).reshape(-1), (np.arange(nd * nd), np.full(nd * nd, par.size))),
                           shape=(nd * nd, n))
        self.terms.append((Fd, None, _term(np.zeros((0, nd, 0)), Jg.tocsr())))
        self.fixed: list[_Block] = []                        # the multipliers' LMIs
        a0, G, stacks = [], [], {}
        for con in constraints:
            stack = getattr(con, STACKED, None)
            if stack is not None:
                stacks.setdefault(stack[0], stack[1:])
                continue
            if isinstance(con, cp.constraints.PSD):
                m = con.args[0].shape[0]
                J, off = symmetrised(*par.affine(con.args[0], n), m)
                self.fixed.append(_Block(off.reshape(1, m, m).astype(complex), 1.0,
                                         [_term(np.eye(m, dtype=complex)[None], J)]))
            elif isinstance(con, cp.constraints.Inequality):
                J, off = par.affine(con.expr, n)               # expr <= 0
                a0.append(-off)
                G.append(-J)
            else:
                raise TypeError(f"the IPM solver does not handle {type(con).__name__} constraints")
        for Y, M in stacks.values():                          # Y_k' M Y_k >= 0, one block for every k
            m = M.shape[0]
            J, off = symmetrised(*par.affine(M, n), m)
            Yc = np.asarray(Y, dtype=complex)
            self.fixed.append(_Block(_sandwich(Yc, off.reshape(m, m)), 1.0, [_term(Yc, J)]))
        self.a0 = np.concatenate(a0) if a0 else np.zeros(0)
        self.G = sp.vstack(G, format="csr") if G else sp.csr_matrix((0, n))
        self.c = np.zeros(n)
        self.c[par.size] = 1.0

    def problem(self, phis: np.ndarray) -> GridProblem:
        """The grid problem at the responses ``phis`` (of :func:`~pipeline.iqc.frequency.responses`)."""
        return GridProblem(self, phis)


class GridProblem:
    """The gridded IQC SDP of one frequency grid, ``min gamma2`` over blocks ``S_j = B_j + A_j(x) >= 0``.

    ``blocks[0]`` holds ``-Lambda_k >= 0`` for every grid frequency, the others the multipliers'
    LMIs of the :class:`GridTemplate`.
    """

    def __init__(self, template: GridTemplate, phis: np.ndarray) -> None:
        T = template
        self.par, self.n_var, self.a0, self.G, self.c = T.par, T.n_var, T.a0, T.G, T.c
        # Lambda_k + eps I <= 0 (the margin on the free inputs, as the cvxpy grid problem)
        base = -(np.conj(np.swapaxes(phis, 1, 2)) @ (T.Fy.T @ T.Fy) @ phis) - T.eps * np.eye(T.nU)
        fterms = []
        for F, off, t in T.terms:
            Y = F @ phis
            if off is not None:
                base -= _sandwich(Y, off)
            fterms.append(replace(t, Y=Y))
        self.blocks = [_Block(base, -1.0, fterms), *T.fixed]            # -Lambda_k >= 0
        self.nu = sum(b.nu for b in self.blocks) + len(self.a0)


def _variables(terms, constraints) -> list[cp.Variable]:
    seen, out = set(), []
    for expr in [M for _, M in terms] + [c.args[0] if isinstance(c, cp.constraints.PSD) else c.expr
                                          for c in constraints]:
        for v in expr.variables():
            if id(v) not in seen:
                seen.add(id(v))
                out.append(v)
    return out


def _solve_spd(H: np.ndarray):
    """A solver for ``H d = r``: Jacobi-scaled Cholesky, regularised if H is numerically singular."""
    scale = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hs = H / scale[:, None] / scale[None, :]
    for reg in (1e-13, 1e-10, 1e-7):
        try:
            fac = sla.cho_factor(Hs + reg * np.eye(len(Hs)), check_finite=False)
            return lambda rhs: sla.cho_solve(fac, rhs / scale, check_finite=False) / scale
        except np.linalg.LinAlgError:
            continue
    lam, V = np.linalg.eigh(Hs)
    lam = np.maximum(lam, 1e-12 * max(lam.max(), 1e-300))
    return lambda rhs: (V @ ((V.T @ (rhs / scale)) / lam)) / scale


def _cold_start(P: GridProblem) -> Iterate:
    """``x = 0``, ``S = s_0 I`` (``s_0`` at least the data's largest entry) and ``Z = 10 I``."""
    scale_p = max(10.0, max(np.abs(b.base).max() for b in P.blocks), np.abs(P.a0).max(initial=0.0))
    eye = [np.broadcast_to(np.eye(b.base.shape[1]), b.base.shape).astype(complex) for b in P.blocks]
    return Iterate(np.zeros(P.n_var), [scale_p * e for e in eye], [10.0 * e for e in eye],
                   np.full(len(P.a0), scale_p), np.full(len(P.a0), 10.0))


STILL_STEP = 1e-2
"""Step length below which an iteration of :func:`solve_grid` counts as not moving the iterate."""


def solve_grid(problem: GridProblem, tol: float = 1e-7, gap_tol: float = 1e-6,
               max_iterations: int = 80, stall: int = 10, verbose: bool = False,
               start: Iterate | None = None, restart_gap: float = 1e-1) -> IPMResult:
    """Mehrotra predictor-corrector from an infeasible start; cvxpy variables are assigned.

    Stops when the primal residual is below ``tol`` and either the relative duality gap is below
    ``gap_tol`` or the gap (below ``100 gap_tol``) has stopped halving over three iterations;
    reports "infeasible" when the primal residual has not shrunk by 10 % over ``stall``
    iterations, and "stalled" (with the point, as after ``max_iterations``) when the primal residual
    is below ``tol`` and both step lengths have stayed below :data:`STILL_STEP` for ``stall``
    iterations: the iterate no longer moves (on the m = 6 UAS loop with the coupled multiplier,
    the last round's finishing solve ran to ``max_iterations`` so, at a gap of 1.2e-4). Only the
    primal point is used (and verified), so the dual residual, which floors near the optimum of
    the larger grids, is reported but not required to vanish.

    ``start``: a point to start from (a refinement round starts from :attr:`IPMResult.restart`
    of the last, :meth:`Iterate.extended` to the new grid), else the cold start ``S = s_0 I``,
    ``Z = 10 I``. The result's ``restart`` is the first iterate whose relative gap fell below
    ``restart_gap`` (an optimum itself lies on the boundary, a poor start for a larger grid);
    ``last`` is the final one (``start=last`` with a smaller ``gap_tol`` goes on from it).
    """
    t_start = time.perf_counter()
    P, n = problem, problem.n_var
    start = start or _cold_start(P)
    x, S, Z, s, z = start.x, start.S, start.Z, start.s, start.z
    restart, ap, ad, still = None, 0.0, 0.0, 0
    norm_b = 1.0 + max(np.linalg.norm(b.base) for b in P.blocks)
    gaps, history = [], []
    Ax = [b.base + b.apply(x) for b in P.blocks]        # B + A(x), then updated with each step

    def dual_residual():
        rd = P.c - sum(b.adjoint(Zi, n) for b, Zi in zip(P.blocks, Z)) - P.G.T @ z
        return np.linalg.norm(rd) / (1.0 + np.linalg.norm(P.c))

    for it in range(1, max_iterations + 1):
        rp = [Si - Ai for Si, Ai in zip(S, Ax)]                      # S - B - A(x)
        rp_s = s - P.a0 - P.G @ x
        mu = (sum(np.einsum("kij,kji->", Si, Zi).real for Si, Zi in zip(S, Z)) + s @ z) / P.nu
        obj = x[-1]
        gap = mu * P.nu / (1.0 + abs(obj))
        res_p = max([np.linalg.norm(r) for r in rp] + [np.abs(rp_s).max(initial=0.0)]) / norm_b
        if verbose:
            print(f"ipm {it:3d} gamma2 {obj:.10g} gap {gap:.2e} res_p {res_p:.2e} "
                  f"res_d {dual_residual():.2e} steps {ap:.2f} {ad:.2f}")
        history.append(res_p)
        if it > stall and res_p > 1e-6 and res_p > 0.9 * history[-1 - stall]:
            return _done(P, "infeasible", None, it, t_start,
                         f"the primal residual stopped decreasing at {res_p:.2e} (from "
                         f"{history[0]:.2e}): the grid LMIs appear infeasible")
        gaps.append(gap)
        if restart is None and gap < restart_gap and res_p < tol:
            restart = Iterate(x, S, Z, s, z)
        # near the optimum the Schur complement is ill-conditioned and the gap and the dual
        # residual floor; the primal point, which is all that is verified, no longer moves then
        stagnant = len(gaps) > 3 and gap > 0.5 * gaps[-4] and gap < 1e2 * gap_tol
        if res_p < tol and (gap < gap_tol or stagnant):
            return _done(P, "optimal", x, it, t_start,
                         f"relative gap {gap:.1e}, dual residual {dual_residual():.1e}",
                         restart, Iterate(x, S, Z, s, z))
        if res_p < tol and still >= stall:
            break                                   # the iterate no longer moves: "stalled" below
        LiS = [_inverse_factor(Si) for Si in S]
        LiZ = [_inverse_factor(Zi) for Zi in Z]
        Sinv = [_herm(np.conj(np.swapaxes(Li, 1, 2)) @ Li) for Li in LiS]
        H = np.zeros((n, n))
        for b, Si, Zi in zip(P.blocks, Sinv, Z):
            b.schur(Si, Zi, H)
        if len(s):
            H += (P.G.T @ sp.diags(z / s) @ P.G).toarray()
        solve = _solve_spd(H)
        # the Newton system A*(dZ) + G' dz = rd (rd = c - A*(Z) - G' z) with the HKM dual step
        # dZ = sigma mu S^-1 - Z - S^-1 dS Z - C, dS = A(dx) - rp (C: the corrector's S^-1 dS_a dZ_a)
        # gives H dx = A*(S^-1 rp Z + sigma mu S^-1 - C) + G'(...) - c, A*(Z) cancelling
        SrZ = [Si @ r @ Zi for Si, Zi, r in zip(Sinv, Z, rp)]
        rhs_p = sum(b.adjoint(M, n) for b, M in zip(P.blocks, SrZ)) + P.G.T @ (z * rp_s / s) - P.c

        def direction(sigma_mu, corr=None):
            C, c = corr if corr is not None else ([0.0] * len(S), 0.0)
            rhs = rhs_p
            if sigma_mu or corr is not None:
                R = [sigma_mu * Si - Ci for Si, Ci in zip(Sinv, C)]
                rhs = rhs + sum(b.adjoint(Ri, n) for b, Ri in zip(P.blocks, R)) + P.G.T @ ((sigma_mu - c) / s)
            dx = solve(rhs)
            Adx = [b.apply(dx) for b in P.blocks]
            dS = [a - r for a, r in zip(Adx, rp)]
            dZ = [_herm(sigma_mu * Si - Zi - Si @ d @ Zi - Ci) for Si, Zi, d, Ci in zip(Sinv, Z, dS, C)]
            ds = P.G @ dx - rp_s
            dz = (sigma_mu - z * ds - s * z - c) / s
            return dx, Adx, dS, dZ, ds, dz

        def steps(dS, dZ, ds, dz):
            ap = min([_max_step(Li, d) for Li, d in zip(LiS, dS)] + [_ratio(s, ds)])
            ad = min([_max_step(Li, d) for Li, d in zip(LiZ, dZ)] + [_ratio(z, dz)])
            return min(1.0, 0.95 * ap), min(1.0, 0.95 * ad)

        dx, _, dS, dZ, ds, dz = direction(0.0)
        ap, ad = steps(dS, dZ, ds, dz)
        mu_aff = (sum(np.einsum("kij,kji->", Si + ap * a, Zi + ad * b).real
                      for Si, a, Zi, b in zip(S, dS, Z, dZ)) + (s + ap * ds) @ (z + ad * dz)) / P.nu
        sigma = min(1.0, (mu_aff / mu) ** 3)
        corr = ([Si @ a @ b for Si, a, b in zip(Sinv, dS, dZ)], ds * dz)
        dx, Adx, dS, dZ, ds, dz = direction(sigma * mu, corr)
        ap, ad = steps(dS, dZ, ds, dz)
        S_new, ap = _positive_update(S, dS, ap)
        Z_new, ad = _positive_update(Z, dZ, ad)
        x, S, s = x + ap * dx, S_new, s + ap * ds
        Ax = [A + ap * a for A, a in zip(Ax, Adx)]
        Z, z = Z_new, z + ad * dz
        still = still + 1 if max(ap, ad) < STILL_STEP else 0
    status = "infeasible" if res_p > 1e-6 else "stalled"
    msg = (f"the primal residual {res_p:.2e} did not vanish in {it} iterations: the grid "
           f"LMIs appear infeasible" if status == "infeasible" else
           f"relative gap {gap:.2e}, dual residual {dual_residual():.2e} after {it} iterations")
    return _done(P, status, x if status == "stalled" else None, it, t_start, msg)


def _done(P: GridProblem, status: str, x, iterations: int, start: float, message: str = "",
          restart: Iterate | None = None, last: Iterate | None = None) -> IPMResult:
    if x is not None:
        P.par.assign(x[:-1])
    return IPMResult(status, None if x is None else x[:-1].copy(), None if x is None else float(x[-1]),
                     iterations, time.perf_counter() - start, message, restart, last)
