"""lftgym: data-driven LFT models of nonlinear systems and Gymnasium falsification environments."""

from __future__ import annotations

from lftgym.envelope import Envelope
from lftgym.errors import (ConfigError, EnvelopeError, LftgymError, ShapeError, SolverError,
                           SynthesisError, TrimError)
from lftgym.integrate import rk4_step, simulate
from lftgym.lft import LFT
from lftgym.linearize import jacobian, linearize
from lftgym.polylpv import PolyLPV
from lftgym.statespace import StateSpace, van_loan, zoh
from lftgym.system import NonlinearSystem

__all__ = [
    "ConfigError", "Envelope", "EnvelopeError", "LFT", "LftgymError", "NonlinearSystem", "PolyLPV",
    "ShapeError", "SolverError", "StateSpace", "SynthesisError", "TrimError", "jacobian",
    "linearize", "rk4_step", "simulate", "van_loan", "zoh",
]

__version__ = "0.1.0"
from lftgym import envs as envs  # registers the environments
