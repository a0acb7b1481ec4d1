"""IQC robustness analysis of uncertain discrete-time LFTs (the paper's Sections V-B and VI-4).

``analyze(lft, uncertainties, performance, solver)`` returns an :class:`IQCResult` whose ``gamma``
is a verified upper bound on the robust l2 gain (or None / inf with a status saying why not).
Descriptions: :class:`SLTV` (D-G or rate-bounded), :class:`NormBounded` (nonlinear or LTI), the
signal IQC :class:`BandedWhite` (passed as ``signals=[...]``), performance :class:`L2Gain`.

Modules: ``analysis`` (``analyze``: checks, output scaling, the route), ``assembly`` (re-centred LFT,
multipliers, LMI terms, numeric checks of a point), ``frequency_route`` (grid rounds, screening,
refinement) and ``whole_circle`` (the whole-circle check at back-offs) over ``frequency`` (grid
LMIs, the symplectic-pencil test) and ``ipm`` (the interior-point method), ``kyp_route`` over
``kyp`` (the KYP LMI), ``sdp`` (solver names, one cvxpy solve), ``result`` (``IQCResult``),
``multipliers`` and ``uncertainty`` (the descriptions), ``hinf`` and ``examples``.
"""

from __future__ import annotations

from pipeline.iqc.analysis import analyze
from pipeline.iqc.hinf import hinf_norm
from pipeline.iqc.result import IQCResult
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded

__all__ = ["BandedWhite", "IQCResult", "L2Gain", "NormBounded", "SLTV", "analyze", "hinf_norm"]
