"""The whole-circle check of a grid solution at back-offs: the smallest raised gamma whose
frequency-domain inequality holds on the whole unit circle (:func:`pipeline.iqc.frequency.fdi_holds`)."""

from __future__ import annotations

import numpy as np

from pipeline.iqc import frequency as fd
from pipeline.iqc.kyp import Augmented

BACKOFF = (0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3)
"""Back-offs ``t`` (verified ``gamma2 (1 + t) + t``) tried at the end of every round of the frequency route."""
BACKOFF_LIMIT = BACKOFF[-1]
"""The largest back-off of a round's check: a gamma verified with a larger one is looser than its grid solution."""
WIDE_BACKOFF = tuple(float(t) for t in np.geomspace(2e-3, 1.0, 28))
"""Back-offs tried once the refinement has ended unverified (up to ``2 gamma2 + 1``, in steps of 26 %)."""


def backed_off(aug: Augmented, num_terms, gamma2: float, largest: tuple | None = None,
               ladder: tuple = BACKOFF) -> tuple[float | None, float | None, tuple]:
    """The smallest ``gamma2 (1 + t) + t``, t in ``ladder``, whose FDI holds on the whole circle.

    ``Lambda`` contains ``-gamma2 Phi^* Fd' Fd Phi``, so it only decreases as gamma2 grows: where
    the largest back-off fails, every smaller one does. The smallest back-off is checked first
    (no back-off is enough most often), then the largest (a round that needs refining costs two
    checks instead of eight), then the smallest that holds is found by bisection (three checks
    more). Returns the verified gamma2 and its ``t`` (or None, None), and ``(Q, failing, lam0)`` of
    :func:`~pipeline.iqc.frequency.fdi_holds` for it (for the largest back-off when none holds).
    Every gamma2 returned passed the check itself. ``largest``: the outcome ``(ok, (Q, failing,
    lam0))`` of the largest back-off's check when already known (a failed one is all it takes).
    """
    if largest is not None and not largest[0]:
        return None, None, largest[1]
    ok, best = check_backoff(aug, num_terms, gamma2, ladder[0])
    if ok:
        return gamma2 * (1 + ladder[0]) + ladder[0], ladder[0], best
    ok, best = largest or check_backoff(aug, num_terms, gamma2, ladder[-1])
    if not ok:
        return None, None, best
    lo, hi = 0, len(ladder) - 1                 # ladder[hi] holds, ladder[lo] fails
    while hi - lo > 1:
        mid = (lo + hi) // 2
        ok, out = check_backoff(aug, num_terms, gamma2, ladder[mid])
        if ok:
            hi, best = mid, out
        else:
            lo = mid
    return gamma2 * (1 + ladder[hi]) + ladder[hi], ladder[hi], best


def check_backoff(aug: Augmented, num_terms, gamma2: float, t: float) -> tuple[bool, tuple]:
    """The whole-circle check at ``gamma2 (1 + t) + t``: ``(holds, (Q, failing, lam0))``."""
    Q = fd.numeric_Q(aug, num_terms, gamma2 * (1 + t) + t, 0.0)
    ok, failing, lam0 = fd.fdi_holds(aug, Q)
    return ok, (Q, failing, lam0)
