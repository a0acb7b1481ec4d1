"""Assembly of the analysis: the LFT re-centred at the middle of the SLTV ranges, the multipliers of
its blocks and signals, their LMI terms and constraints, and the numeric checks of a found point
(well-posedness, the multipliers' own conditions)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lftgym.errors import ConfigError, ShapeError
from lftgym.lft import LFT
from pipeline.iqc.coupled import couple
from pipeline.iqc.kyp import Augmented, PlantSignals
from pipeline.iqc.multipliers import BandedWhiteMultiplier, NormBoundedMultiplier, SLTVMultiplier
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded


def recentre(lft: LFT, centers: np.ndarray) -> dict[str, np.ndarray]:
    """Partition of G after ``vartheta = C varphi + vartheta_t``, ``C = diag(centers)``.

    ``varphi = S (G_wx x + G_ww vartheta_t + G_wu u)`` with ``S = (I - G_ww C)^{-1}``; the x and y
    rows gain ``G_rw C S G_w*``.
    """
    part = lft.partition()
    nw = lft.size
    try:
        S = np.linalg.solve(np.eye(nw) - part["ww"] * centers[None, :], np.eye(nw))
    except np.linalg.LinAlgError as exc:
        raise ShapeError("the LFT is not well posed at the centre of the SLTV bounds "
                         "(I - G_ww C is singular); check G or the bounds") from exc
    out = {}
    for c in "xwu":
        gw = part["w" + c]
        phi = S @ gw
        out["w" + c] = phi
        for r in "xy":
            out[r + c] = part[r + c] + (part[r + "w"] * centers[None, :]) @ phi
    return out


def _multipliers(lft: LFT, uncertainties: Mapping, inputs: list[int], signals: Sequence):
    unknown = sorted(set(uncertainties) - set(lft.block_names))
    if unknown:
        raise ConfigError(f"descriptions given for block(s) {unknown} that the LFT does not have; "
                          f"its blocks are {list(lft.block_names)}")
    missing = [b for b in lft.block_names if b not in uncertainties]
    if missing:
        raise ConfigError(f"no description for block(s) {missing}; give each Delta block an SLTV "
                          f"or NormBounded description")
    mults, centers, keep, start = [], np.zeros(lft.size), [], 0
    for name, r in lft.block_sizes.items():
        desc = uncertainties[name]
        chans = np.arange(start, start + r)
        if isinstance(desc, SLTV):
            centers[chans] = desc.center
            mults.append(SLTVMultiplier(name, desc, chans, chans))
            keep.extend(chans)
        elif isinstance(desc, NormBounded):
            rows, cols = desc.shape or (r, r)
            if rows > r or cols > r:
                raise ConfigError(f"block {name!r} has size {r} but NormBounded shape is {desc.shape}; "
                                  f"rows and cols must be at most the block size")
            mults.append(NormBoundedMultiplier(name, desc, chans[:cols], chans[:rows]))
            keep.extend(chans[:rows])
        else:
            raise ConfigError(f"block {name!r}: description must be SLTV or NormBounded, got {type(desc).__name__}")
        start += r
    used: set[int] = set()
    for k, sdesc in enumerate(signals):
        if not isinstance(sdesc, BandedWhite):
            raise ConfigError(f"signals[{k}] must be a BandedWhite description, got {type(sdesc).__name__}")
        bad = [c for c in sdesc.channels if c not in inputs]
        if bad:
            raise ConfigError(f"BandedWhite channel(s) {bad} are not performance inputs {inputs}")
        if used & set(sdesc.channels):
            raise ConfigError(f"input channel(s) {sorted(used & set(sdesc.channels))} have two signal IQCs")
        used |= set(sdesc.channels)
        mults.append(BandedWhiteMultiplier(f"signal{k}", sdesc, np.asarray(sdesc.channels)))
    n_q = 0
    for m in mults:
        m.q_slice = slice(n_q, n_q + m.n_q)
        n_q += m.n_q
    return mults, centers, np.asarray(keep, dtype=int), n_q


def well_posed(sig: PlantSignals, mults) -> bool:
    """Sufficient test that ``I - G_ww Delta`` is invertible for every admissible Delta.

    For a grouping of the channels into blocks ``Delta_j`` with ``||Delta_j|| <= b_j``, the
    spectral radius of ``G_ww Delta`` is at most that of ``N_ij = ||G_ww[i, j]|| b_j``, so
    ``rho(N) < 1`` suffices. Three groupings are tried: every SLTV channel alone (a superset of
    ``rho I``; it proves the nilpotent G_ww of LFTs realised from polynomial LPV models), one group
    per block, and a single group (``||G_ww diag(b)|| < 1``).
    """
    fine, coarse = [], []
    for m in mults:
        if isinstance(m, (SLTVMultiplier, NormBoundedMultiplier)):
            b = m.desc.radius if isinstance(m, SLTVMultiplier) else m.desc.beta
            r, c = list(m.phi_rows), list(sig.theta_pos[m.theta_cols])
            coarse.append((r, c, b))
            fine += ([([i], [j], b) for i, j in zip(r, c)] if isinstance(m, SLTVMultiplier)
                     else [(r, c, b)])
    if not coarse:
        return True
    gww = sig.phi(slice(None))[:, sig.nx:sig.nx + sig.n_theta]
    rows = [i for r, _, _ in coarse for i in r]
    cols = np.concatenate([c for _, c, _ in coarse])
    scale = np.concatenate([np.full(len(c), b) for _, c, b in coarse])
    if np.linalg.norm(gww[np.ix_(rows, cols)] * scale, 2) < 1.0:
        return True
    for groups in (fine, coarse):
        N = np.array([[np.linalg.norm(gww[np.ix_(ri, cj)], 2) * b for _, cj, b in groups]
                      for ri, _, _ in groups])
        if np.max(np.abs(np.linalg.eigvals(N))) < 1.0:
            return True
    return False


def numeric_terms_and_problems(mults, aug):
    """The LMI terms of the multipliers at their found values, and what fails of the point's own checks
    (well-posedness, the norm-bounded multipliers' conditions, a negative band integral)."""
    terms, problems = [], []
    if not well_posed(aug.sig, mults):
        problems.append("well-posedness of the loop (I - G_ww Delta invertible) could not be "
                        "established by the block small-gain test")
    for m in mults:
        terms += m.numeric_terms(aug, aug.sig)
        if isinstance(m, NormBoundedMultiplier):
            problems += m.check()
        if isinstance(m, BandedWhiteMultiplier) and np.any(m.weights @ m._x() < -1e-12):
            problems.append(f"{m.name}: band integral of the multiplier is negative")
    return terms, problems


def assemble(lft: LFT, uncertainties: Mapping, performance: L2Gain | None = None,
             signals: Sequence[BandedWhite] = (), *, coupled: bool | Sequence[Sequence[str]] = False,
             coupled_rates: bool = False):
    """Validate the inputs and build the augmented system, multipliers, LMI terms and constraints.

    ``coupled`` adds the full-block multiplier of :mod:`pipeline.iqc.coupled` over the SLTV
    blocks (True: one group of all of them; a list of lists of block names: one per group), and
    ``coupled_rates`` one over their increment channels too (:func:`pipeline.iqc.coupled.couple`).
    Returns ``(aug, multipliers, terms, constraints)``, or None when the re-centred nominal is
    not Schur stable. Used by :func:`pipeline.iqc.analysis.analyze`; handy to size a problem without solving it.
    """
    if lft.dt is None:
        raise ConfigError("analyze needs a discrete-time LFT (dt set); discretise it first")
    if not isinstance(uncertainties, Mapping):
        raise ConfigError("uncertainties must map block names to SLTV / NormBounded descriptions")
    inputs, outputs = (performance or L2Gain()).resolve(lft.nu, lft.ny)
    mults, centers, keep, n_q = _multipliers(lft, uncertainties, inputs, signals)
    if coupled is not False:
        mults = couple(mults, None if coupled is True else coupled, rates=coupled_rates)
    sig = PlantSignals(recentre(lft, centers), keep, n_q, inputs, outputs)
    if sig.nx and np.max(np.abs(np.linalg.eigvals(sig.A))) >= 1.0:
        return None
    aug = Augmented(sig)
    for m in mults:
        m.register(aug, sig)
    aug.finalize()
    terms = [t for m in mults for t in m.terms(aug, sig)]
    cons = [c for m in mults for c in m.constraints()]
    return aug, mults, terms, cons
