"""The IQC analysis of a closed loop whose parameters are described by data (the paper's Section VI-4).

The SLTV blocks get the ranges and rate bounds taken from the coverage data
(:func:`pipeline.coverage_data.sltv_bounds`), the modelling error Delta_E enters as a norm-bounded
block ``E`` from the loop's outputs to its inputs (:func:`pipeline.interconnect.add_error_block`)
with the falsified bound beta, and the sensor-noise channels get the banded white noise IQC. The
result is summarised as the study reports it (:meth:`pipeline.iqc.result.IQCResult.summary`).
Beside every gamma stands its lower bound: the worst frozen-parameter gain over the same box
(:func:`frozen_closed_loop`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict

from lftgym.lft import LFT
from pipeline.interconnect import add_error_block
from pipeline.iqc.analysis import analyze
from pipeline.iqc.frozen import frozen_bound
from pipeline.iqc.uncertainty import SLTV, BandedWhite, L2Gain, NormBounded


def _signals(white_channels: Sequence[int], omega: float, poles: Sequence[float]) -> list[BandedWhite]:
    """The banded white noise IQC on ``white_channels`` (none without channels)."""
    return [BandedWhite(channels=white_channels, omega=omega, poles=tuple(poles))] if white_channels else []


def analyze_closed_loop(closed: LFT, bounds: dict, beta: float | None, *, white_channels: Sequence[int],
                        rate_bounds: bool, basis_length: int, pole: float, nonlinear_error: bool, omega: float,
                        poles: Sequence[float], solver: str, method: str, grid: int, max_rounds: int,
                        eps: float, coupled: bool = False) -> dict:
    """gamma of the closed loop ``closed`` without (``beta`` None) or with the Delta_E block.

    Parameters
    ----------
    closed : LFT
        The closed loop from the disturbance d to the performance output, its Delta blocks named
        as ``bounds``.
    bounds : dict
        Per block ``{"range": [lower, upper], "rate": r}`` (:func:`pipeline.coverage_data.sltv_bounds`).
    beta : float or None
        The Delta_E bound (eq. (14)); None: the analysis without Delta_E.
    white_channels : sequence of int
        Disturbance channels with the banded white noise IQC over ``[-omega, omega]`` with basis
        poles ``poles`` (empty: no signal IQC).
    rate_bounds, basis_length, pole : bool, int, float
        Rate-bounded SLTV multipliers (False: D-G scalings) and their basis.
    nonlinear_error : bool
        Delta_E nonlinear (static multiplier) or LTI.
    solver, method, grid, max_rounds, eps, coupled
        As for :func:`pipeline.iqc.analysis.analyze` (``coupled``: the full-block multiplier over
        all SLTV blocks beside the per-block ones).

    Returns
    -------
    dict
        :meth:`~pipeline.iqc.result.IQCResult.summary` with the seconds of the analysis, ``beta``,
        the Delta size and the number of states of the analysed LFT.
    """
    unc = {name: SLTV(tuple(b["range"]), rate=b["rate"] if rate_bounds else None, basis_length=basis_length,
                      pole=pole) for name, b in bounds.items()}
    lft = closed
    if beta is not None:
        lft = add_error_block(closed, "E")
        unc["E"] = NormBounded(beta, nonlinear=nonlinear_error, shape=(closed.ny, closed.nu))
    start = time.perf_counter()
    outcome = analyze(lft, unc, L2Gain(), solver=solver, signals=_signals(white_channels, omega, poles),
                      method=method, grid=grid, max_rounds=max_rounds, eps=eps, coupled=coupled).summary()
    return {**outcome, "seconds": time.perf_counter() - start, "beta": beta, "delta_size": lft.size,
            "n_states": lft.nx}


def frozen_closed_loop(closed: LFT, bounds: dict, *, white_channels: Sequence[int], omega: float,
                       poles: Sequence[float], points_per_axis: int) -> dict:
    """The frozen-parameter lower bound of every gamma of ``closed`` over the box of ``bounds``
    (:func:`pipeline.iqc.frozen.frozen_bound`, with the signal IQC of :func:`analyze_closed_loop`).

    Delta_E at 0 and constant parameters are admissible for every analysis of the closed loop, with
    Delta_E or without, so one bound serves them all.

    Returns
    -------
    dict
        The fields of :class:`~pipeline.iqc.frozen.FrozenBound` (``gamma`` the lower bound, ``point``
        the worst frozen parameters, ...) and ``status`` "computed".
    """
    box = {name: SLTV(tuple(b["range"])) for name, b in bounds.items()}      # a frozen point ignores the rates
    found = frozen_bound(closed, box, L2Gain(), signals=_signals(white_channels, omega, poles),
                         points_per_axis=points_per_axis)
    return {**asdict(found), "status": "computed"}
