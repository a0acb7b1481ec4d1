"""Reading a study's results (the dict of :meth:`pipeline.study.study.Study.run`): its error pairs, their
Delta_E bounds and the IQC entries, and the formats of numbers and of lists of m that the report,
the findings and the plots share.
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


def delta_e_bound(entry: dict) -> float:
    """The Delta_E bound the IQC analysis uses: the ``iqc`` pair's larger bound (agent, Monte Carlo).

    Parameters
    ----------
    entry : dict
        ``res["error_gain"][m]``: ``{"iqc": E, "eom": E}``.
    """
    return bound(entry["iqc"])


def iqc_entry(res: dict, m: int, label: str) -> dict:
    """The IQC analysis ``label`` ("nominal" or "error") of m, :data:`NOT_ANALYSED` if the run has none."""
    return res["iqc"].get(f"{m}-{label}", NOT_ANALYSED)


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
