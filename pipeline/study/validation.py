"""One validation pass over the study's settings, before anything runs.

:func:`validate` checks every field of a :class:`~pipeline.study.config.StudyConfig`: its type,
its range, name or seed (:data:`RULES`; every float finite), the agents and the SDP solver named,
the settings that must agree with each other, and the memory the settings ask for
(:mod:`pipeline.study.resources`). :func:`check_against_system` adds what needs the system, once it
is built and still before the first stage; :func:`check_setting` checks one setting, for commands
whose options are study settings (``lftgym lpv``). ``python -m pipeline``, :class:`Study`, and
``lftgym lpv`` use them; the environments and the LTI types use the same scalar checks
(:mod:`lftgym._checks`).
"""

from __future__ import annotations

import math
import typing
from typing import Any

from lftgym.errors import ConfigError
from pipeline.study import settings
from pipeline.study.config import SYSTEMS, StudyConfig

#: open interval (0, inf): a positive finite number
_POSITIVE = {"low": 0.0, "open_low": True}
#: the range, choice or seed rule of each setting (:func:`pipeline.study.settings.check_fields`);
#: every field is also checked for its type, and every float for being finite
RULES: dict[str, dict[str, Any]] = {
    "system.name": {"choices": SYSTEMS},
    "system.airspeed": _POSITIVE,
    "system.dt": _POSITIVE,
    "system.turbulence": {"choices": ("light", "moderate", "none")},
    "pnlss.degree": {"low": 2},
    "pnlss.samples": {"low": 2},
    "pnlss.sigma": {"low": 0.0, "choices": ("auto",)},
    "pnlss.sample": {"choices": ("envelope", "nonlinear")},
    "pnlss.seed": {"seed": True},
    "lpv.local_passes": {"low": 0},
    "coverage.budget": {"low": 1},
    "coverage.database": {"low": 1},
    "coverage.n_segments": {"low": 1},
    "coverage.segment_steps": {"low": 1},
    "coverage.L_v": {"low": 0.0},
    "coverage.L_v_fraction": {"low": 0.0, "high": 1.0},
    "coverage.selection": {"choices": ("discrepancy", "grid")},
    "coverage.bins": {"low": 1},
    "coverage.patience": {"low": 1},
    "coverage.md_samples": {"low": 1},
    "coverage.initial_fraction": {"low": 0.0, "high": 1.0},
    "coverage.seed": {"seed": True},
    "cfnn.ms": {"low": 1},
    "cfnn.epochs": {"low": 1},
    "cfnn.patience": {"low": 1},
    "cfnn.lr": _POSITIVE,
    "cfnn.sigma_bar": {"low": 0.0},
    "cfnn.batch_size": {"low": 1},
    "cfnn.val_fraction": {"low": 0.0, "high": 1.0, "open_low": True, "open_high": True},
    "cfnn.max_seconds": _POSITIVE,
    "cfnn.seed": {"seed": True},
    "choice.max_ratio": {"low": 0.0},
    "choice.extra": {"low": 1},
    "error_gain.budget": {"low": 1},
    "error_gain.horizon_s": _POSITIVE,
    "error_gain.segment_s": _POSITIVE,
    "error_gain.pairs": {"choices": ("iqc", "eom")},
    "error_gain.seed": {"seed": True},
    "error_gain.sandwich_budget": {"low": 1},
    "error_gain.workers": {"low": 1},
    "iqc.timeout_s": _POSITIVE,
    "iqc.workers": {"low": 1},
    "iqc.ms": {"low": 0},
    "iqc.method": {"choices": ("frequency", "kyp")},
    "iqc.grid": {"low": 2},
    "iqc.eps": _POSITIVE,
    "iqc.max_rounds": {"low": 0},
    "iqc.basis_length": {"low": 1},
    "iqc.pole": {"low": -1.0, "high": 1.0, "open_low": True, "open_high": True},
    "iqc.omega": {"low": 0.0, "high": math.pi, "open_low": True},
    "iqc.poles": {"low": -1.0, "high": 1.0, "open_low": True, "open_high": True},
    "iqc.margin": {"low": 0.0},
    "iqc.delta_e": {"choices": ("eom", "iqc")},
    "iqc.frozen_points_per_axis": {"low": 2},
    "iqc.box_scales": {"low": 0.0, "high": 1.0, "open_low": True},
}


def check_setting(key: str, value: Any, *, name: str | None = None) -> Any:
    """Check one setting, ``"section.field"``, as :func:`validate` does (its type and its rule).

    For commands whose options are study settings (``lftgym lpv --samples``): ``name`` is what
    the message calls it (default ``key``). Returns ``value``.
    """
    section, field_name = key.split(".")
    hints = typing.get_type_hints(typing.get_type_hints(StudyConfig)[section])
    settings.check_value(value, hints[field_name], name or key, RULES.get(key, {}))
    return value


def validate(config: StudyConfig) -> None:
    """Check every setting that can be checked without computing anything, in one pass.

    Each field's type and its rule in :data:`RULES` (ranges, names, seeds; every float finite),
    the agents' and the SDP solver's names, the settings that must agree with each other, and
    what the settings would ask of the machine's memory (:mod:`pipeline.study.resources`). What
    needs the system (the number l of LPV parameters bounds ``cfnn.ms`` and ``iqc.ms``, the
    variables named by ``lpv.order``) is checked by ``python -m pipeline`` once the system is
    built, still before the first stage (:func:`check_against_system`).

    Raises
    ------
    ConfigError
        Naming the first setting that is wrong and what to change.
    """
    from agents import NAMES, check_spec
    from pipeline.iqc.sdp import check_solver
    from pipeline.study.resources import check_memory
    if not isinstance(config, StudyConfig):
        raise ConfigError(f"the settings must be a StudyConfig, got {type(config).__name__}")
    settings.check_fields(config, RULES)
    for key, spec in (("coverage.agent", config.coverage.agent), ("error_gain.agent", config.error_gain.agent)):
        if spec not in NAMES:          # a spec with settings ("policy:path=DIR"): made, its folder read
            check_spec(spec, key)
    check_solver(config.iqc.solver, config.iqc.method, key="iqc.solver")
    env = config.envelope
    if not len(env.names) == len(env.lower) == len(env.upper):
        raise ConfigError(f"envelope.names, envelope.lower and envelope.upper must have equal lengths, "
                          f"got {len(env.names)}, {len(env.lower)}, {len(env.upper)}")
    eg = config.error_gain
    if eg.horizon_s is not None and eg.segment_s is not None and eg.horizon_s < eg.segment_s:
        raise ConfigError(f"error_gain.horizon_s ({eg.horizon_s:g} s) is shorter than one segment "
                          f"(error_gain.segment_s = {eg.segment_s:g} s); lengthen the horizon or shorten "
                          "the segments")
    if "iqc" not in eg.pairs or len(set(eg.pairs)) != len(eg.pairs):
        raise ConfigError(f"error_gain.pairs must be ['iqc'] or ['iqc', 'eom'] (the IQC analysis uses the "
                          f"iqc pair's bound), got {eg.pairs!r}")
    missing = [s for s in config.iqc.delta_e if s not in eg.pairs]
    if missing or len(set(config.iqc.delta_e)) != len(config.iqc.delta_e):
        raise ConfigError(f"iqc.delta_e {config.iqc.delta_e!r} must name distinct error pairs of error_gain.pairs "
                          f"{eg.pairs!r} (the Delta_E bounds Table III is analysed with)")
    if len(set(config.iqc.box_scales)) != len(config.iqc.box_scales):
        raise ConfigError(f"iqc.box_scales {config.iqc.box_scales} must be distinct")
    if len(set(config.iqc.poles)) != len(config.iqc.poles):
        raise ConfigError(f"iqc.poles {config.iqc.poles} must be distinct (the basis of the banded white "
                          "noise multipliers)")
    check_memory(config)


def check_against_system(config: StudyConfig, *, nonlinear: tuple[str, ...], variables: tuple[str, ...],
                         envelope: tuple[str, ...], channels: tuple[str, ...]) -> None:
    """The settings that need the system, checked once it is built and before the first stage.

    ``cfnn.ms``, ``iqc.ms`` and ``choice.extra`` against an upper bound of l, the names of
    ``lpv.order``, ``coverage.selection_variables`` and ``error_gain.signals``, the grid of the
    run selection (``coverage.bins`` cells per selection variable) and the memory of the stages
    with the system's sizes (:func:`pipeline.study.resources.check_memory`).

    Parameters
    ----------
    config : StudyConfig
    nonlinear : tuple of str
        The variables that enter f or h nonlinearly; each LPV parameter is one of them, so their
        number bounds l.
    variables : tuple of str
        The names of ``z = [x; u]``.
    envelope : tuple of str
        The envelope's variables.
    channels : tuple of str
        The disturbance channels an error search may search (needed only with ``error_gain.signals``).

    Raises
    ------
    ConfigError
        Naming the setting and what the system allows.
    """
    from pipeline.study.resources import check_memory
    l_max = len(nonlinear)
    why = (f"the system's f and h depend nonlinearly on {l_max} variable(s) ({', '.join(nonlinear)}), "
           f"so the LPV model has l <= {l_max} parameters")
    for key, values in (("cfnn.ms", config.cfnn.ms), ("choice.extra", config.choice.extra)):
        bad = [m for m in values or () if m >= l_max]
        if bad:
            raise ConfigError(f"{key} {bad}: a reduced size m must be below l; {why}")
    bad = [m for m in config.iqc.ms or () if m > l_max]
    if bad:
        raise ConfigError(f"iqc.ms {bad}: no such model can be chosen (m = 0, a reduced size, or l); {why}")
    for key, names, known in (("lpv.order", config.lpv.order, variables),
                              ("coverage.selection_variables", config.coverage.selection_variables, envelope),
                              ("error_gain.signals", config.error_gain.signals, channels)):
        unknown = [n for n in names or () if n not in known]
        if unknown:
            raise ConfigError(f"{key} {unknown} are not among the system's names {list(known)}")
    dims = len(config.coverage.selection_variables or [v for v in nonlinear if v in envelope] or envelope)
    if config.coverage.bins ** dims >= 2**62:
        raise ConfigError(f"coverage.bins = {config.coverage.bins} makes {config.coverage.bins}^{dims} grid cells "
                          f"over the {dims} selection variables, more than a cell index can count; lower it")
    check_memory(config, n_nonlinear=l_max, n_variables=len(variables))
