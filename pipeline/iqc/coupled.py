"""A full-block multiplier that couples the SLTV blocks (valid for any rate of variation).

The per-block D-G scalings of :mod:`pipeline.iqc.multipliers` see each parameter alone. After
re-centring, the stacked SLTV channels satisfy ``w = Delta v`` with
``Delta = diag(rho_t,i I_{r_i})``, ``|rho_t,i| <= h_i``; in the normalised output
``w_n = H^{-1} w`` (``H = diag(h_i I_{r_i})``) the parameters lie in ``[-1, 1]``. For a
full-block multiplier ``Pi = [[Q, S], [S', R]]`` on ``(v, w_n)`` (Scherer 2001, "LPV control and
full block multipliers", Automatica 37),

``[v; w_n]' Pi [v; w_n] = v' (Q + S Sigma + Sigma S' + Sigma R Sigma) v >= 0``  for every
``Sigma = diag(sigma_i I_{r_i})``, ``sigma in [-1, 1]^k``,

holds at every time step if it holds at the ``2^k`` vertices and every diagonal block
``R_ii <= 0`` (then the form is concave in each ``sigma_i`` alone, so its minimum over the box
lies at a vertex). The IQC is hard and holds for ``tau Delta``, ``tau in [0, 1]`` (the box
contains the centre), so it may be added to the per-block multipliers of the analysis: a sum of
valid multipliers is valid. With ``Q = D``, ``R = -D``, ``S`` skew and ``D`` block diagonal it
is the D-G scaling, so the sum is never worse; what it adds are the off-diagonal blocks of
``Q``, ``S`` and ``R`` that couple different parameters. The increment channels of the
rate-bounded blocks, ``q_i = delta_i eta_i`` with ``|delta_i| <= nu_i``, have the same structure,
and the same multiplier couples them (``rates``).

:func:`couple` returns the multipliers of :func:`pipeline.iqc.assembly.assemble` with this one
added; ``analyze(..., coupled=True)`` uses it.
"""

from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np

from lftgym.errors import ConfigError
from pipeline.iqc.ipm import STACKED
from pipeline.iqc.multipliers import Multiplier, SLTVMultiplier

MAX_BLOCKS = 8
"""Most SLTV blocks coupled (the vertex LMIs number ``2^k``)."""


class CoupledSLTVMultiplier(Multiplier):
    """The full-block multiplier of the module docstring on the channels of several SLTV blocks.

    Parameters
    ----------
    name : str
        Its name in :attr:`pipeline.iqc.IQCResult.multipliers`.
    blocks : list of SLTVMultiplier
        The blocks coupled (each with a positive radius; with ``rates``, a positive rate and a
        basis longer than 1).
    rates : bool
        Couple the increment channels ``(eta, q) = (eta, delta eta)`` of the rate-bounded blocks
        (``|delta_i| <= nu_i``, the swapping lemma of :mod:`pipeline.iqc.multipliers`) instead of
        the parameter channels ``(v, w)``: the same vertex conditions hold for ``delta``'s box.
    """

    def __init__(self, name: str, blocks: list[SLTVMultiplier], rates: bool = False) -> None:
        super().__init__(name)
        self.blocks, self.rates = blocks, rates
        sizes = [b.n_q if rates else b.r for b in blocks]
        self.radius = np.concatenate([np.full(k, b.desc.rate if rates else b.desc.radius)
                                      for b, k in zip(blocks, sizes)])
        n = int(sum(sizes))
        self.Q = cp.Variable((n, n), symmetric=True, name=f"Q_{name}")
        self.S = cp.Variable((n, n), name=f"S_{name}")
        self.R = cp.Variable((n, n), symmetric=True, name=f"R_{name}")
        self.variables = [self.Q, self.S, self.R]
        edges = np.cumsum([0] + sizes)
        self._diag = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
        self._vertices = [np.repeat(sig, sizes) for sig in itertools.product((-1.0, 1.0), repeat=len(blocks))]

    def register(self, aug, sig) -> None:
        return None

    def _F(self, aug, sig) -> np.ndarray:
        """``[v; w / h]`` (or ``[eta; q / nu]``) of the blocks, stacked, over ``[X; U]``."""
        if self.rates:
            v = [aug.next_state(b.f_v) for b in self.blocks]
            w = [aug.lift(sig.q(b.q_slice)) for b in self.blocks]
        else:
            v = [aug.lift(sig.phi(b.phi_rows)) for b in self.blocks]
            w = [aug.lift(sig.theta(b.theta_cols)) for b in self.blocks]
        return np.vstack([*v, np.vstack(w) / self.radius[:, None]])

    def _Pi(self, Q, S, R):
        if isinstance(Q, np.ndarray):
            return np.block([[Q, S], [S.T, R]])
        return cp.bmat([[Q, S], [S.T, R]])

    def terms(self, aug, sig):
        return [(self._F(aug, sig), self._Pi(self.Q, self.S, self.R))]

    @staticmethod
    def _vertex(Q, S, R, s):
        """``Q + S Sigma + Sigma S' + Sigma R Sigma`` at the vertex ``diag(s)``."""
        if isinstance(Q, np.ndarray):
            SS = S * s[None, :]
            return Q + SS + SS.T + (s[:, None] * R) * s[None, :]
        E = np.diag(s)
        return Q + S @ E + E @ S.T + E @ R @ E

    def constraints(self):
        """The vertex LMIs (tagged for :mod:`pipeline.iqc.ipm` as one family, ``[I; Sigma]' Pi [I; Sigma] >= 0``)
        and ``R_ii <= 0``."""
        n = len(self.radius)
        Y = np.stack([np.vstack([np.eye(n), np.diag(s)]) for s in self._vertices])
        family = (id(self), Y, self._Pi(self.Q, self.S, self.R))
        out = []
        for s in self._vertices:
            V = self._vertex(self.Q, self.S, self.R, s)
            con = 0.5 * (V + V.T) >> 0
            setattr(con, STACKED, family)
            out.append(con)
        out += [-self.R[sl, sl] >> 0 for sl in self._diag]
        return out

    def _values(self):
        """``Q, S, R`` at the solution, shifted so that every constraint holds exactly.

        ``R`` is shifted by ``-t I`` until each ``R_ii <= 0``, then ``Q`` by ``+t I`` until every
        vertex matrix is positive semidefinite (``Sigma^2 = I``, so the first shift lowers each
        vertex matrix by ``t I`` exactly).
        """
        Q, S, R = (np.asarray(v.value, dtype=float) for v in (self.Q, self.S, self.R))
        Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
        top = max(float(np.linalg.eigvalsh(R[sl, sl]).max()) for sl in self._diag)
        if top > 0:
            R = R - top * np.eye(len(R))
        low = min(float(np.linalg.eigvalsh(self._vertex(Q, S, R, s)).min()) for s in self._vertices)
        if low < 0:
            Q = Q - low * np.eye(len(Q))
        return Q, S, R

    def numeric_terms(self, aug, sig):
        return [(self._F(aug, sig), self._Pi(*self._values()))]

    def found(self):
        Q, S, R = self._values()
        return {"Q": Q, "S": S, "R": R}


def couple(mults: list, groups: list[list[str]] | None = None, *, rates: bool = False) -> list:
    """``mults`` with a :class:`CoupledSLTVMultiplier` per group of SLTV blocks added.

    Parameters
    ----------
    mults : list
        The multipliers of :func:`pipeline.iqc.assembly.assemble`.
    groups : list of lists of block names, optional
        Which blocks to couple (each group gets its own multiplier, named ``coupled:<names>``);
        None: one group of every SLTV block. Blocks of zero radius are left out, and a group
        of fewer than two blocks adds nothing.
    rates : bool
        Also couple the increment channels of the groups' rate-bounded blocks (a second
        multiplier per group, ``coupled-rates:<names>``; blocks without increment channels are
        left out of it).

    The multipliers added have no filters and no increment channels of their own, so the
    others' channel layout does not change.
    """
    sltv = {m.name: m for m in mults if isinstance(m, SLTVMultiplier) and m.desc.radius > 0}
    chosen = [list(sltv)] if groups is None else [list(g) for g in groups]
    unknown = sorted({n for g in chosen for n in g} - {m.name for m in mults})
    if unknown:
        raise ConfigError(f"coupled group names {unknown} are not blocks of the analysis "
                          f"{[m.name for m in mults]}")
    out = list(mults)
    for group in chosen:
        for kind in ("parameters", "rates") if rates else ("parameters",):
            blocks = [sltv[n] for n in group if n in sltv and (kind == "parameters" or sltv[n].n_q)]
            if len(blocks) < 2:
                continue
            if len(blocks) > MAX_BLOCKS:
                raise ConfigError(f"{len(blocks)} SLTV blocks in one coupled group: the full-block "
                                  f"multiplier needs 2^k vertex LMIs, at most 2^{MAX_BLOCKS}; split the group")
            prefix = "coupled:" if kind == "parameters" else "coupled-rates:"
            out.append(CoupledSLTVMultiplier(prefix + ",".join(b.name for b in blocks), blocks,
                                             rates=kind == "rates"))
    return out
