"""Basis filters and the IQC multiplier of each description, with its constraints.

Sign convention (used everywhere in :mod:`pipeline.iqc`): a multiplier is a list of
quadratic forms ``z' M z`` on filtered signals ``z`` (outputs of the basis filters driven by
the block's input ``v = varphi`` and output ``w = vartheta``) such that, for every admissible
uncertainty or signal, ``sum_k z(k)' M z(k) >= 0`` (pointwise in k for the SLTV and static
norm-bounded multipliers, over the whole time axis for the dynamic ones). The analysis LMI then
adds ``+ z' M z`` to the dissipation inequality, see :mod:`pipeline.iqc.kyp`.

SLTV blocks are analysed after re-centring, ``rho = c + rho_t`` with ``c = (a + b) / 2`` and
``|rho_t| <= h = (b - a) / 2``, so the D-G scaling
``Pi = [[-ab D, (a+b)/2 D + G], [(a+b)/2 D - G, -D]]`` of the issue becomes
``[[h^2 D, G], [G', -D]]`` on ``(v, w) = (varphi, rho_t varphi)``:
``[v; rho_t v]' Pi [v; rho_t v] = (h^2 - rho_t^2) v' D v >= 0`` for D >= 0 and G skew. It is
used in the balanced form ``[[h D, G], [G', -D / h]]`` (D divided by h, the same set of
multipliers), so that D does not scale with ``1 / h^2`` (282-fold between the UAS's widest and
narrowest ranges): the interior-point method took 42 instead of 69 iterations on the UAS m = 6
grid problem with Delta_E, and as many as before on three others.

Rate-bounded SLTV (discrete swapping lemma, derivation)
-------------------------------------------------------
Let ``xi^v`` be the state of the basis filter ``xi(k+1) = A_psi xi + B_psi v`` of
``psi = col(1, 1/(z-p), ..., 1/(z-p)^(L-1))`` (a chain of lags: ``xi_1(k+1) = p xi_1 + v``,
``xi_i(k+1) = p xi_i + xi_{i-1}``) or of ``col(1, 1/(z-p_1), ..., 1/(z-p_n))`` (parallel lags,
``SLTV.poles``), driven by ``v``, and ``xi^w`` the same filter driven by ``w = rho v``. With
``delta(k) = rho(k+1) - rho(k)`` the swapping error ``e = xi^w - rho xi^v`` obeys (rho is a
scalar, so it commutes with ``A_psi`` and ``B_psi``)
``e(k+1) = A_psi (e + rho xi^v) + B_psi rho v - rho(k+1) (A_psi xi^v + B_psi v) = A_psi e - q(k)``
with ``q = delta eta`` and ``eta(k) = xi^v(k+1)``.
So ``s = xi^w - e`` is a filter state, ``s(k+1) = A_psi s + B_psi w + q``, and exactly
``rho(k) [v; xi^v(k)] = [w; s(k)]`` for zero initial states. The block is therefore replaced by
the extended block ``(v, eta) -> (w, q) = (rho v, delta eta)`` with two pointwise constraints:
the D-G scaling on ``(zeta, rho zeta) = ([v; xi^v], [w; s])`` with full ``D >= 0`` and skew
``G`` of size ``r L``, and a D-G scaling ``[[nu^2 D_2, G_2], [G_2', -D_2]]`` (balanced likewise) on
``(eta, q)`` for ``|delta| <= nu``. Both hold at every time step, so the IQC is hard. For
``L = 1`` there is no filter and no ``q``: the D-G scaling again; for ``nu = 0`` there is no ``q``.
A smaller ``nu`` only shrinks the set, so it never gives a larger gamma.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from pipeline.iqc.uncertainty import SLTV, BandedWhite, NormBounded


@dataclass(frozen=True)
class Filter:
    """A discrete state-space filter ``f(k+1) = A f + B s``, ``z = C f + D s``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def kron(self, m: int) -> Filter:
        """The same filter on each of ``m`` channels, ordered by basis element first."""
        eye = np.eye(m)
        return Filter(*(np.kron(M, eye) for M in (self.A, self.B, self.C, self.D)))


def chain_basis(length: int, pole: float) -> Filter:
    """``psi(z) = col(1, 1/(z-p), ..., 1/(z-p)^(L-1))`` as a chain of L - 1 first-order lags."""
    n = length - 1
    A = pole * np.eye(n) + np.eye(n, k=-1)
    B = np.eye(n, 1)
    C = np.vstack([np.zeros((1, n)), np.eye(n)])
    D = np.eye(length, 1)
    return Filter(A, B, C, D)


def pole_basis(poles) -> Filter:
    """``psi(z) = col(1, 1/(z-p_1), ..., 1/(z-p_n))`` with distinct poles, n parallel lags."""
    n = len(poles)
    return Filter(np.diag(np.asarray(poles, float)), np.ones((n, 1)),
                  np.vstack([np.zeros((1, n)), np.eye(n)]), np.eye(n + 1, 1))


def sltv_basis(desc: SLTV) -> Filter:
    """The basis filter of a rate-bounded SLTV description: the chain, or parallel lags at ``desc.poles``."""
    return chain_basis(desc.basis_length, desc.pole) if desc.poles is None else pole_basis(desc.poles)


def band_weights(omega: float, poles) -> np.ndarray:
    """``[omega, int_0^omega Re 1/(e^{iw} - p_i) dw ...]``: the band integral of each basis term.

    ``Re 1/(e^{iw} - p) = sum_{n>=0} p^n cos((n+1) w)`` integrates to
    ``atan(p sin(omega) / (1 - p cos(omega))) / p`` (``sin(omega)`` at ``p = 0``).
    """
    out = [omega]
    for p in poles:
        out.append(np.sin(omega) if p == 0 else np.arctan(p * np.sin(omega) / (1 - p * np.cos(omega))) / p)
    return np.asarray(out)


def _skew(n: int, name: str) -> tuple[cp.Expression, list[cp.Variable]]:
    """A skew-symmetric n x n expression from n(n-1)/2 free variables."""
    m = n * (n - 1) // 2
    if m == 0:
        return cp.Constant(np.zeros((n, n))), []
    g = cp.Variable(m, name=name)
    iu = np.triu_indices(n, 1)
    T = np.zeros((n * n, m))
    T[iu[0] + n * iu[1], np.arange(m)] = 1.0   # column-major (order="F") vec
    T[iu[1] + n * iu[0], np.arange(m)] = -1.0
    return cp.reshape(T @ g, (n, n), order="F"), [g]


def _psd_part(M: np.ndarray) -> np.ndarray:
    """The nearest PSD matrix (negative eigenvalues clipped to zero)."""
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.maximum(lam, 0.0)) @ V.T


def _dg(D, G, h):
    """``[[h D, G], [G', -D / h]]`` (``[[0, G], [G', -D]]`` for ``h = 0``), cvxpy expressions or arrays."""
    s = h if h > 0 else 1.0
    if isinstance(D, np.ndarray):
        return np.block([[h * h / s * D, G], [G.T, -D / s]])
    return cp.bmat([[h * h / s * D, G], [G.T, -D / s]])


class Multiplier:
    """Base class: a multiplier registers its filters, then gives quadratic terms ``(F, M)``.

    Subclasses set ``n_q`` (extra inputs of the extended block), implement ``register(aug, sig)``,
    ``terms(aug)`` (cvxpy), ``constraints()``, ``numeric_terms(aug)`` (at the solution, after
    making the constraints hold exactly) and ``found()``.
    """

    n_q = 0
    q_slice: slice = slice(0, 0)

    def __init__(self, name: str) -> None:
        self.name = name
        self.variables: list[cp.Variable] = []

    def constraints(self) -> list[cp.Constraint]:
        return []

    def found(self) -> dict[str, np.ndarray]:
        return {}


class SLTVMultiplier(Multiplier):
    """D-G scaling (``rate`` None) or the rate-bounded multiplier of the module docstring."""

    def __init__(self, name: str, desc: SLTV, phi_rows: np.ndarray, theta_cols: np.ndarray) -> None:
        super().__init__(name)
        self.desc, self.phi_rows, self.theta_cols = desc, phi_rows, theta_cols
        self.r = len(phi_rows)
        self.L = 1 if desc.rate is None else desc.length
        self.n_q = self.r * (self.L - 1) if (desc.rate is not None and desc.rate > 0) else 0
        n = self.r * self.L
        self.D = cp.Variable((n, n), symmetric=True, name=f"D_{name}")
        self.G, gv = _skew(n, f"G_{name}")
        self.variables = [self.D, *gv]
        if self.n_q:
            m = self.n_q
            self.D2 = cp.Variable((m, m), symmetric=True, name=f"D2_{name}")
            self.G2, gv2 = _skew(m, f"G2_{name}")
            self.variables += [self.D2, *gv2]

    def register(self, aug, sig) -> None:
        v, w = sig.phi(self.phi_rows), sig.theta(self.theta_cols)
        if self.L == 1:
            return
        basis = sltv_basis(self.desc).kron(self.r)
        self.f_v = aug.add_filter(basis, v)
        nq = basis.A.shape[0]
        drive = np.vstack([w, sig.q(self.q_slice)]) if self.n_q else w
        Bs = np.hstack([basis.B, np.eye(nq)]) if self.n_q else basis.B
        Ds = np.zeros((self.r * self.L, drive.shape[0]))
        Ds[:self.r, :self.r] = np.eye(self.r)
        self.f_s = aug.add_filter(Filter(basis.A, Bs, basis.C, Ds), drive)

    def _blocks(self, aug, sig):
        if self.L == 1:
            return [aug.lift(sig.phi(self.phi_rows)), aug.lift(sig.theta(self.theta_cols))]
        out = [aug.output(self.f_v), aug.output(self.f_s)]
        if self.n_q:
            out += [aug.next_state(self.f_v), aug.lift(sig.q(self.q_slice))]
        return out

    def _terms(self, aug, sig, D, G, D2=None, G2=None):
        F = self._blocks(aug, sig)
        terms = [(np.vstack(F[:2]), _dg(D, G, self.desc.radius))]
        if self.n_q:
            terms.append((np.vstack(F[2:]), _dg(D2, G2, self.desc.rate)))
        return terms

    def terms(self, aug, sig):
        return self._terms(aug, sig, self.D, self.G, *((self.D2, self.G2) if self.n_q else ()))

    def constraints(self):
        out = [self.D >> 0]
        return out + ([self.D2 >> 0] if self.n_q else [])

    def _values(self):
        D, G = _psd_part(self.D.value), self.G.value
        vals = {"D": D, "G": 0.5 * (G - G.T)}
        if self.n_q:
            G2 = self.G2.value
            vals.update(D2=_psd_part(self.D2.value), G2=0.5 * (G2 - G2.T))
        return vals

    def numeric_terms(self, aug, sig):
        v = self._values()
        return self._terms(aug, sig, v["D"], v["G"], v.get("D2"), v.get("G2"))

    def found(self):
        return self._values()


class NormBoundedMultiplier(Multiplier):
    """``x (beta^2 |v|^2 - |w|^2)``: x >= 0 static, or ``x(z) = psi^* X psi >= 0`` for LTI blocks.

    The positivity of ``x(z)`` on the unit circle is imposed by the KYP lemma,
    ``[A B]' Q [A B] - [I 0]' Q [I 0] + [C D]' X [C D] >= 0`` for the basis ``(A, B, C, D)``.
    """

    def __init__(self, name: str, desc: NormBounded, phi_rows: np.ndarray, theta_cols: np.ndarray) -> None:
        super().__init__(name)
        self.desc, self.phi_rows, self.theta_cols = desc, phi_rows, theta_cols
        self.L = 1 if desc.nonlinear else desc.basis_length
        self.X = cp.Variable((self.L, self.L), symmetric=True, name=f"X_{name}")
        self.variables = [self.X]
        if self.L > 1:
            self.Q = cp.Variable((self.L - 1, self.L - 1), symmetric=True, name=f"Q_{name}")
            self.variables.append(self.Q)

    def register(self, aug, sig) -> None:
        if self.L > 1:
            basis = chain_basis(self.L, self.desc.pole)
            self.f_v = aug.add_filter(basis.kron(len(self.phi_rows)), sig.phi(self.phi_rows))
            self.f_w = aug.add_filter(basis.kron(len(self.theta_cols)), sig.theta(self.theta_cols))

    def _terms(self, aug, sig, X):
        b2 = self.desc.beta ** 2
        if self.L == 1:
            Fv, Fw = aug.lift(sig.phi(self.phi_rows)), aug.lift(sig.theta(self.theta_cols))
        else:
            Fv, Fw = aug.output(self.f_v), aug.output(self.f_w)
        kv, kw = np.eye(len(self.phi_rows)), np.eye(len(self.theta_cols))
        kr = np.kron if isinstance(X, np.ndarray) else cp.kron
        return [(Fv, b2 * kr(X, kv)), (Fw, -kr(X, kw))]

    def terms(self, aug, sig):
        return self._terms(aug, sig, self.X)

    def _positivity(self, X, Q):
        f = chain_basis(self.L, self.desc.pole)
        W, E, H = np.hstack([f.A, f.B]), np.eye(self.L - 1, self.L), np.hstack([f.C, f.D])
        return W.T @ Q @ W - E.T @ Q @ E + H.T @ X @ H

    def constraints(self):
        if self.L == 1:
            return [self.X >= 0]
        K = self._positivity(self.X, self.Q)
        return [0.5 * (K + K.T) >> 0]

    def _X(self):
        X = np.atleast_2d(self.X.value)
        if self.L == 1:
            return np.maximum(X, 0.0)
        return X

    def numeric_terms(self, aug, sig):
        return self._terms(aug, sig, self._X())

    def check(self) -> list[str]:
        """Violations of the positivity of x(z) at the solution (empty when it holds)."""
        if self.L == 1:
            return []
        K = self._positivity(self._X(), self.Q.value)
        lam = np.linalg.eigvalsh(0.5 * (K + K.T)).min()
        return [] if lam >= -1e-10 * max(1.0, np.abs(K).max()) else [
            f"{self.name}: multiplier positivity LMI has eigenvalue {lam:.3e} < 0"]

    def found(self):
        out = {"X": self._X()}
        if self.L > 1:
            out["Q"] = self.Q.value
        return out


class BandedWhiteMultiplier(Multiplier):
    """Per channel ``pi_j = 2 x_0j + 2 sum_i x_ij Re 1/(z - p_i)``, ``int_0^omega pi_j >= 0``."""

    def __init__(self, name: str, desc: BandedWhite, d_cols: np.ndarray) -> None:
        super().__init__(name)
        self.desc, self.d_cols = desc, d_cols
        self.m, self.n = len(d_cols), len(desc.poles)
        self.x = cp.Variable((self.n + 1, self.m), name=f"x_{name}")
        self.variables = [self.x]
        self.weights = band_weights(desc.omega, desc.poles)

    def register(self, aug, sig) -> None:
        self.f = aug.add_filter(pole_basis(self.desc.poles).kron(self.m), sig.d(self.d_cols))

    def _M(self, x):
        n, m = self.n, self.m
        if isinstance(x, np.ndarray):
            M = np.zeros(((n + 1) * m, (n + 1) * m))
            M[:m, :m] = np.diag(2 * x[0])
            for i in range(1, n + 1):
                M[i * m:(i + 1) * m, :m] = M[:m, i * m:(i + 1) * m] = np.diag(x[i])
            return M
        Z = np.zeros((m, m))
        rows = [[2 * cp.diag(x[0])] + [cp.diag(x[i]) for i in range(1, n + 1)]]
        rows += [[cp.diag(x[i])] + [Z] * n for i in range(1, n + 1)]
        return cp.bmat(rows)

    def terms(self, aug, sig):
        return [(aug.output(self.f), self._M(self.x))]

    def constraints(self):
        return [self.weights @ self.x >= 0]

    def _x(self):
        x = np.array(self.x.value)
        # make the band integral exactly non-negative (a rounding-size shift of x_0)
        deficit = np.minimum(self.weights @ x, 0.0)
        x[0] -= deficit / self.weights[0]
        return x

    def numeric_terms(self, aug, sig):
        return [(aug.output(self.f), self._M(self._x()))]

    def found(self):
        return {"x": self._x()}
