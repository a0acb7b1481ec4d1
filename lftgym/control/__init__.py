"""Controller synthesis: discrete-time H-infinity by LMIs."""

from __future__ import annotations

from lftgym.control.hinf import HinfStateFeedback, bounded_real_gamma, hinf_norm

__all__ = ["HinfStateFeedback", "bounded_real_gamma", "hinf_norm"]
