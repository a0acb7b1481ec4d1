"""Falsification environments: ErrorGain (eq. (14)) and Coverage (Section VI-2), with exact answers.

Importing this package registers ``lftgym/ErrorGain-v0`` and ``lftgym/Coverage-v0`` (string entry
points, each with a native batched ``vector_entry_point``); the UAS case study is only built when
an environment that needs it is constructed (the UAS classes import it in their constructors).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from lftgym.envs.base import FalsificationEnv
from lftgym.envs.coverage import Coverage
from lftgym.envs.error_gain import ErrorGain, lti_error_gain
from lftgym.envs.exact import exact_gain
from lftgym.envs.pairs import ErrorPair, LTIPair, SmallSystemPair
from lftgym.envs.uas_pair import UASPair
from lftgym.envs.signals import Signal, SignalSet
from lftgym.envs.vector import FalsificationVectorEnv

_ENVS = {
    "lftgym/ErrorGain-v0": ("lftgym.envs.error_gain:ErrorGain", "lftgym.envs.vector:error_gain_vector"),
    "lftgym/Coverage-v0": ("lftgym.envs.coverage:Coverage", "lftgym.envs.vector:coverage_vector"),
}
for _id, (_entry, _vector) in _ENVS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry, vector_entry_point=_vector)


__all__ = ["Coverage", "ErrorGain", "ErrorPair", "FalsificationEnv", "FalsificationVectorEnv", "LTIPair",
           "Signal", "SignalSet", "SmallSystemPair", "UASPair", "exact_gain", "lti_error_gain"]
