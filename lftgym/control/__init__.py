"""Controller synthesis and analysis: discrete H-infinity state feedback (Riccati), norms, LMI cross-checks."""

from __future__ import annotations

from lftgym.control.hinf import hinf_norm
from lftgym.control.lmi import bounded_real_gamma, lmi_optimal_level
from lftgym.control.riccati import HinfStateFeedback

__all__ = ["HinfStateFeedback", "bounded_real_gamma", "hinf_norm", "lmi_optimal_level"]
