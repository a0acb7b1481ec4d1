"""Reading a study's results (the dict of :meth:`pipeline.study.study.Study.run`): its error pairs, their
Delta_E bounds and the IQC entries with their lower bounds, and the formats of numbers and of lists
of m that the report, the findings and the plots share.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: the error pairs, in the order of Table II
PAIRS = ("eom", "iqc")
PAIR_TEXT = {"eom": "EOM only (the paper's Delta_E)", "iqc": "what the IQC sees"}
#: the entry of an IQC analysis the run did not make
NOT_ANALYSED = {"gamma": None, "verified": False, "status": "not analysed", "lmi_dim": None, "seconds": None}


def pairs_of(errors: dict) -> list[str]:
    """The error pairs this run has, in the order of :data:`PAIRS`."""
    return [p for p in PAIRS if errors and all(p in e for e in errors.values())]


def bound(e: dict) -> float:
    """The larger of the agent's and Monte Carlo's bound of one error pair."""
    values = [v for v in (e.get("agent_bound"), e.get("mc_bound")) if v is not None]
    return max(values)


def iqc_entry(res: dict, m: int, label: str) -> dict:
    """The IQC analysis ``label`` ("nominal", "eom" or "iqc": without Delta_E, with the eom or the iqc
    pair's bound) of m, :data:`NOT_ANALYSED` if the run has none."""
    return res["iqc"].get(f"{m}-{label}", NOT_ANALYSED)


def settings_of(res: dict) -> list[str]:
    """The Delta_E settings (error pairs whose bound an analysis used) of this run, in the order of :data:`PAIRS`."""
    return [s for s in PAIRS if any(k.endswith(f"-{s}") for k in res["iqc"])]


def with_lower_bound(entry: dict, frozen: dict, *, delta_e: str | None, beta: float | None,
                     box_scale: float) -> dict:
    """An analysis' entry with its Delta_E setting and the frozen lower bound beside it.

    Adds ``delta_e`` (None, "eom" or "iqc"), ``beta``, ``box_scale``, ``lower_bound`` (the worst
    frozen-parameter gain over the box, :func:`pipeline.iqc.closed_loop.frozen_closed_loop`; None
    where that stage gave none), ``lower_bound_point`` (the worst frozen parameters),
    ``lower_bound_found_by``, ``lower_bound_stable``, ``lower_bound_status`` and ``ratio``
    (gamma / lower bound for a verified gamma, else None).
    """
    lower = frozen.get("gamma") if frozen.get("status") == "computed" else None
    ratio = None
    if entry.get("verified") and entry.get("gamma") is not None and lower is not None and 0 < lower < np.inf:
        ratio = float(entry["gamma"]) / float(lower)
    return {**entry, "delta_e": delta_e, "beta": beta, "box_scale": box_scale, "lower_bound": lower,
            "lower_bound_point": frozen.get("point"), "lower_bound_found_by": frozen.get("found_by"),
            "lower_bound_stable": frozen.get("stable"), "lower_bound_status": frozen.get("status"),
            "lower_bound_seconds": frozen.get("seconds"), "ratio": ratio}


def sig4(v: Any) -> str:
    """A number to four significant digits ("-" for a missing one)."""
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return format(float(v), ".4g")


def ms_text(values) -> str:
    """``m = 1, 2`` (``no m`` for none)."""
    values = list(values)
    return "m = " + ", ".join(str(m) for m in values) if values else "no m"
