"""The exception family of lftgym: each message says what was wrong and what to do."""

from __future__ import annotations


class LftgymError(Exception):
    """Base class of every error raised on purpose by lftgym, agents and pipeline."""


class ShapeError(LftgymError, ValueError):
    """An array has the wrong shape, or contains NaN or inf."""


class EnvelopeError(LftgymError, ValueError):
    """An envelope is malformed (lower > upper, unknown names) or a point lies outside it."""


class ConfigError(LftgymError, ValueError):
    """A setting is unknown, of the wrong type, or out of its range."""


class TrimError(LftgymError, RuntimeError):
    """No trim condition exists (or none was found) for the requested flight condition."""


class SolverError(LftgymError, RuntimeError):
    """A numerical solver failed, or returned a result that does not verify."""


class SynthesisError(SolverError):
    """A controller synthesis problem is infeasible or was not solved."""
