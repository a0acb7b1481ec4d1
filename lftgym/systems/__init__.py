"""Systems shipped with lftgym: the fixed-wing UAS case study and small systems for tests."""

from __future__ import annotations

from lftgym.systems.small import SmallSystem, academic, duffing, pendulum

__all__ = ["SmallSystem", "academic", "duffing", "pendulum"]
