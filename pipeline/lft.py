"""Exact, small LFT realisation of a polynomial LPV system (the paper's eq. (2) from eq. (1)).

Method
------
1. Structured decomposition: every term ``rho^alpha M_alpha`` is rank-factorised,
   ``M_alpha = U V^T`` (SVD, balanced), and realised as a chain ``U rho_{i1} ... rho_{id} V^T``
   of ``d = |alpha|`` Delta blocks of size ``rank(M_alpha)``; the letters ``i1..id`` of the word
   are the parameters of ``alpha`` sorted by a *letter order*. The terms side by side give an
   exact LFT, of the naive size ``sum_alpha |alpha| rank(M_alpha)`` (:func:`naive_size`).
2. n-D (structured) Kalman reduction: with ``A = G_22``, ``B = G_21``, ``C = G_12``, the
   smallest block-structured subspace ``V = V_1 + ... + V_l`` (``V_i`` in the coordinates of
   block ``i``) that contains ``Im B`` and satisfies ``P_i A V in V_i`` is built by a Krylov-type
   iteration with orthonormal bases; projecting onto it (``T = diag(K_i)``, orthogonal)
   removes the uncontrollable part exactly, because ``Delta T = T Delta_r``. The dual
   iteration on ``(A^T, C^T)`` removes the unobservable part. The result is minimal among the
   realisations of the same *non-commutative* polynomial (Beck & Doyle, 1999), so the letter
   order matters; :func:`realize` tries several letter orders, keeps the smallest, then
   respells one term at a time while that shrinks the result (a local search).

Rank decisions: the coefficients are first divided by their largest spectral norm (the scale
is restored on the output side), so every test is against one scale; a direction counts when
its singular value exceeds ``rtol`` (default ``1e-10``). The result is verified: ``matrices``
must match the PolyLPV to ``1e-9`` relative at random parameter values, else
:class:`~lftgym.errors.SolverError` asks for a smaller ``rtol``.

References
----------
Sinha, Muniraj, Farhood, eqs. (1), (2). C. L. Beck and J. C. Doyle, "A necessary and sufficient
minimality condition for uncertain systems", IEEE TAC 44(10), 1999.
"""

from __future__ import annotations

import itertools

import numpy as np

from lftgym._checks import as_finite_array
from lftgym.errors import ConfigError, ShapeError, SolverError
from lftgym.lft import LFT
from lftgym.polylpv import PolyLPV

#: Relative accuracy the realisation is verified to.
VERIFY_RTOL = 1e-9
#: Most spellings of one term tried by the local search.
MAX_SPELLINGS = 24


def _rank_factor(m: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``m = U V^T`` with ``rank`` columns, singular values split evenly between U and V."""
    u, s, vt = np.linalg.svd(m, full_matrices=False)
    r = int(np.sum(s > tol))
    root = np.sqrt(s[:r])
    return u[:, :r] * root, vt[:r].T * root


def naive_size(lpv: PolyLPV, *, by: str = "rank", rtol: float = 1e-10) -> int:
    """Delta size of a naive realisation: one copy of rho_i per power per monomial.

    Parameters
    ----------
    lpv : PolyLPV
    by : {"rank", "entry"}
        ``"rank"``: each term ``rho^alpha M_alpha`` on its own, a chain of ``|alpha|`` blocks of
        size ``rank(M_alpha)``, so ``sum_alpha |alpha| rank(M_alpha)`` (the starting point of
        :func:`realize`). ``"entry"``: each non-zero scalar entry of each ``M_alpha`` on its own,
        ``sum_alpha |alpha| nnz(M_alpha)``.
    rtol : float
        Ranks and non-zeros are decided relative to the largest spectral norm (largest
        magnitude) of the non-constant coefficients.
    """
    if by not in ("rank", "entry"):
        raise ConfigError(f"by must be 'rank' or 'entry', got {by!r}")
    degrees = lpv.exponents.sum(axis=1)
    coefs = lpv.coefficients[degrees > 0]
    if coefs.size == 0:
        return 0
    if by == "entry":
        tol = rtol * np.max(np.abs(coefs))
        return int(sum(d * np.count_nonzero(np.abs(c) > tol) for d, c in zip(degrees[degrees > 0], coefs)))
    tol = rtol * max(np.linalg.norm(c, 2) for c in coefs)
    return int(sum(d * np.linalg.matrix_rank(c, tol=tol) for d, c in zip(degrees[degrees > 0], coefs)))


def block_lower_bounds(lpv: PolyLPV, *, n_points: int = 3, seed: int = 0, rtol: float = 1e-9
                       ) -> dict[str, int]:
    """Lower bounds on each r_i of any exact LFT of ``lpv``.

    Fixing every parameter but ``rho_i`` turns an LFT of ``M(rho)`` into an LFT of the univariate
    polynomial ``N_0 + rho_i N_1 + ... + rho_i^d N_d`` with a Delta block of size ``r_i``, and the
    smallest such block is the rank of the block Hankel matrix ``[N_{j+k-1}]_{j,k=1..d}`` (the
    McMillan degree of ``sum_k N_k s^-k``). The bound is the largest rank over ``n_points``
    random values of the other parameters in ``[-1, 1]``; an ``r_i`` equal to it is minimal.
    """
    rng = np.random.default_rng(seed)
    exps, coefs = lpv.exponents, lpv.coefficients
    bounds = {}
    for i, name in enumerate(lpv.param_names):
        d = int(exps[:, i].max())
        best = 0
        for _ in range(n_points if d else 0):
            rho = rng.uniform(-1.0, 1.0, lpv.n_params)
            rho[i] = 1.0                                # each term's factors in the other parameters
            others = lpv.monomials(rho)
            n_k = [np.einsum("t,trc->rc", others * (exps[:, i] == k), coefs) for k in range(d + 1)]
            zero = np.zeros_like(n_k[0])
            hankel = np.block([[n_k[j + k + 1] if j + k + 1 <= d else zero for k in range(d)]
                               for j in range(d)])
            scale = np.abs(hankel).max()
            if scale > 0:
                best = max(best, int(np.linalg.matrix_rank(hankel, tol=rtol * scale)))
        bounds[name] = best
    return bounds


def _terms(lpv: PolyLPV, rtol: float):
    """Balanced rank factors ``(letters, U, V)`` of the normalised non-constant terms, and the scale."""
    degrees = lpv.exponents.sum(axis=1)
    nonconst = np.flatnonzero(degrees > 0)
    scale = max((np.linalg.norm(lpv.coefficients[t], 2) for t in nonconst), default=0.0)
    if scale == 0.0:
        return [], 1.0
    terms = []
    for t in nonconst:
        u, v = _rank_factor(lpv.coefficients[t] / scale, rtol)
        if u.shape[1]:
            letters = tuple(i for i in range(lpv.n_params) for _ in range(lpv.exponents[t, i]))
            terms.append((letters, u, v))
    return terms, scale


def _chain(terms, words, lpv: PolyLPV):
    """Chain realisation ``U rho_w1 ... rho_wd V^T`` of every term: (A, B, C, block index lists)."""
    l = lpv.n_params
    count = [0] * l
    for word, (_, u, _) in zip(words, terms):
        for i in word:
            count[i] += u.shape[1]
    offset = np.concatenate([[0], np.cumsum(count)]).astype(int)
    nw = int(offset[-1])
    A = np.zeros((nw, nw))
    B = np.zeros((nw, lpv.nx + lpv.nu))
    C = np.zeros((lpv.nx + lpv.ny, nw))
    used = list(offset[:-1])
    for word, (_, u, v) in zip(words, terms):
        r = u.shape[1]
        slots = []
        for i in word:
            slots.append(np.arange(used[i], used[i] + r))
            used[i] += r
        C[:, slots[0]] = u                         # output U theta_1
        for a, b in zip(slots[:-1], slots[1:]):   # phi_j = theta_{j+1}
            A[np.ix_(a, b)] = np.eye(r)
        B[slots[-1], :] = v.T                      # phi_d = V^T [x; u]
    blocks = [np.arange(offset[i], offset[i + 1]) for i in range(l)]
    return A, B, C, blocks


def _orth(v: np.ndarray, basis: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal directions of ``v`` outside span(``basis``) with singular value > ``tol``."""
    if v.shape[1] == 0 or v.shape[0] == 0:
        return np.zeros((v.shape[0], 0))
    for _ in range(2):                            # project twice: re-orthogonalisation
        v = v - basis @ (basis.T @ v)
    u, s, _ = np.linalg.svd(v, full_matrices=False)
    q = u[:, s > tol]
    q = q - basis @ (basis.T @ q)
    return np.linalg.qr(q)[0] if q.shape[1] else q


def _reachable(A: np.ndarray, B: np.ndarray, blocks: list[np.ndarray], tol: float) -> list[np.ndarray]:
    """Orthonormal bases ``K_i`` of the smallest structured subspace containing Im B, A-invariant."""
    bases = [np.zeros((len(ix), 0)) for ix in blocks]
    new = [B[ix] for ix in blocks]
    while True:
        fresh = [_orth(new[i], bases[i], tol) for i in range(len(blocks))]
        if not any(q.shape[1] for q in fresh):
            return bases
        bases = [np.hstack([k, q]) for k, q in zip(bases, fresh)]
        embed = np.zeros((A.shape[1], sum(q.shape[1] for q in fresh)))
        col = 0
        for ix, q in zip(blocks, fresh):
            embed[ix, col:col + q.shape[1]] = q
            col += q.shape[1]
        image = A @ embed
        new = [image[ix] for ix in blocks]


def _project(A, B, C, blocks, bases):
    """Restrict (A, B, C) to the block-diagonal orthonormal basis ``diag(bases)``."""
    nw = A.shape[0]
    sizes = [k.shape[1] for k in bases]
    T = np.zeros((nw, sum(sizes)))
    start = 0
    new_blocks = []
    for ix, k in zip(blocks, bases):
        T[ix, start:start + k.shape[1]] = k
        new_blocks.append(np.arange(start, start + k.shape[1]))
        start += k.shape[1]
    return T.T @ A @ T, T.T @ B, C @ T, new_blocks


def reduce_structured(A: np.ndarray, B: np.ndarray, C: np.ndarray, blocks: list[np.ndarray],
                      *, tol: float = 1e-10):
    """n-D Kalman reduction: remove the uncontrollable, then the unobservable, structured part.

    Parameters
    ----------
    A, B, C : array
        ``G_22``, ``G_21``, ``G_12`` of an LFT (Delta channels in the order of ``blocks``).
    blocks : list of int arrays
        Channel indices of each Delta block, contiguous and in order.
    tol : float
        Absolute singular-value threshold of the rank decisions.

    Returns
    -------
    A, B, C, blocks
        The reduced matrices and the new block index lists.
    """
    A, B, C, blocks = _project(A, B, C, blocks, _reachable(A, B, blocks, tol))
    At, Ct, Bt, blocks = _project(A.T, C.T, B.T, blocks, _reachable(A.T, C.T, blocks, tol))
    return At.T, Bt.T, Ct.T, blocks


def _letter_orders(l: int, letter_orders) -> list[tuple[int, ...]]:
    if letter_orders == "auto":
        if l <= 4:
            return list(itertools.permutations(range(l)))
        ident = tuple(range(l))
        cands = [ident, ident[::-1]]
        for i in range(l):
            rest = tuple(j for j in ident if j != i)
            cands += [(i,) + rest, rest + (i,)]
        return list(dict.fromkeys(cands))
    if letter_orders == "all":
        if l > 7:
            raise ConfigError(f"letter_orders='all' would try {l}! orders; use 'auto' or give a list")
        return list(itertools.permutations(range(l)))
    orders = [tuple(int(i) for i in o) for o in letter_orders]
    for o in orders:
        if sorted(o) != list(range(l)):
            raise ConfigError(f"each letter order must be a permutation of range({l}), got {o}")
    if not orders:
        raise ConfigError("letter_orders is empty; give at least one order, or 'auto'")
    return orders


def _assemble(lpv: PolyLPV, A, B, C, blocks, scale, dt) -> LFT:
    nx, nu, ny = lpv.nx, lpv.nu, lpv.ny
    nw = A.shape[0]
    m0 = lpv.matrices(np.zeros(lpv.n_params))
    G = np.zeros((nx + nw + ny, nx + nw + nu))
    rows_out = np.r_[0:nx, nx + nw:nx + nw + ny]
    cols_in = np.r_[0:nx, nx + nw:nx + nw + nu]
    G[np.ix_(rows_out, cols_in)] = m0
    G[rows_out, nx:nx + nw] = scale * C
    G[nx:nx + nw, cols_in] = B
    G[nx:nx + nw, nx:nx + nw] = A
    return LFT(G, nx, {name: len(ix) for name, ix in zip(lpv.param_names, blocks)}, nu, ny, dt)


def verify(lpv: PolyLPV, lft: LFT, *, n_points: int = 8, seed: int = 0, scale=None) -> float:
    """Largest relative error ``||LFT.matrices - PolyLPV.matrices||_F / ||PolyLPV.matrices||_F``.

    The points are uniform in ``[-scale_i, scale_i]`` (default 1).
    """
    scale = np.ones(lpv.n_params) if scale is None else np.asarray(scale, dtype=float)
    rho = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_points, lpv.n_params)) * scale
    want = lpv.matrices(rho)
    got = lft.matrices(rho)
    size = np.maximum(np.linalg.norm(want, axis=(-2, -1)), np.finfo(float).tiny)
    return float(np.max(np.linalg.norm(got - want, axis=(-2, -1)) / size))


def realize(lpv: PolyLPV, *, rtol: float = 1e-10, letter_orders="auto", local_passes: int = 2,
            param_scale=None, dt: float | None = None) -> LFT:
    """An exact, small LFT ``(G, Delta = diag(rho_i I_ri))`` of a polynomial LPV system, eq. (2).

    Parameters
    ----------
    lpv : PolyLPV
    rtol : float
        Relative threshold of every rank decision (see the module docstring).
    letter_orders : "auto", "all" or list of permutations
        Orders of the parameters used to spell the monomials as words; the smallest result is
        kept. ``"auto"``: all orders for up to 4 parameters, else the identity, its reverse and
        each parameter moved first or last.
    local_passes : int
        Passes of a local search from the best letter order: each term in turn is respelled
        (every distinct order of its letters, up to :data:`MAX_SPELLINGS`) and the change kept
        when the reduced size drops; 0 turns it off.
    param_scale : array, optional
        Typical magnitude of each parameter (default 1); the realisation is computed in
        ``rho / param_scale`` and verified over ``[-param_scale, param_scale]``.
    dt : float, optional
        Sample time stored in the LFT.

    Returns
    -------
    LFT
        Blocks named after ``lpv.param_names``, in that order (a parameter the matrix does not
        depend on gets a block of size 0).

    Raises
    ------
    SolverError
        If the result does not match the PolyLPV to 1e-9 relative (then lower ``rtol``).
    """
    if not isinstance(lpv, PolyLPV):
        raise ShapeError(f"realize takes a PolyLPV, got {type(lpv).__name__}")
    if not (isinstance(rtol, float) and 0 < rtol < 1e-3):
        raise ConfigError(f"rtol must be a float in (0, 1e-3), got {rtol!r}")
    if not isinstance(local_passes, (int, np.integer)) or local_passes < 0:
        raise ConfigError(f"local_passes must be a non-negative integer, got {local_passes!r}")
    l = lpv.n_params
    if param_scale is None:
        work, s = lpv, np.ones(l)
    else:
        s = as_finite_array(param_scale, "param_scale", ndim=1)
        if s.shape != (l,) or np.any(s <= 0):
            raise ConfigError(f"param_scale must hold {l} positive numbers, got {param_scale!r}")
        scaled = lpv.coefficients * lpv.monomials(s)[:, None, None]
        work = PolyLPV(lpv.param_names, dict(zip(map(tuple, lpv.exponents), scaled)), lpv.nx, lpv.nu)
    terms, scale = _terms(work, rtol)

    def reduced(words):
        return reduce_structured(*_chain(terms, words, work), tol=rtol)

    best_words, best = None, None
    for order in _letter_orders(l, letter_orders):
        rank = {p: i for i, p in enumerate(order)}
        words = [tuple(sorted(letters, key=rank.__getitem__)) for letters, _, _ in terms]
        result = reduced(words)
        if best is None or result[0].shape[0] < best[0].shape[0]:
            best_words, best = words, result
    for _ in range(local_passes):           # local search: respell one term at a time
        improved = False
        for t, (letters, _, _) in enumerate(terms):
            for word in list(dict.fromkeys(itertools.permutations(letters)))[:MAX_SPELLINGS]:
                if word == best_words[t]:
                    continue
                words = best_words[:t] + [word] + best_words[t + 1:]
                result = reduced(words)
                if result[0].shape[0] < best[0].shape[0]:
                    best_words, best, improved = words, result, True
        if not improved:
            break
    A, B, C, blocks = best
    # Back to rho: theta_i = (rho_i / s_i) phi_i, so divide the phi rows of block i by s_i.
    row_scale = np.concatenate([np.full(len(ix), 1.0 / s[i]) for i, ix in enumerate(blocks)]) \
        if A.shape[0] else np.zeros(0)
    lft = _assemble(lpv, A * row_scale[:, None], B * row_scale[:, None], C, blocks, scale, dt)
    err = verify(lpv, lft, scale=s)
    if not err <= VERIFY_RTOL:
        raise SolverError(f"the LFT realisation does not reproduce the PolyLPV: relative error "
                          f"{err:.2e} > {VERIFY_RTOL:g}; lower rtol (now {rtol:g}) or pass param_scale")
    return lft
