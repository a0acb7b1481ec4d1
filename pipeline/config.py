"""The settings of ``python -m pipeline``: one typed section per stage, defaults written down here.

The defaults are the full study on the fixed-wing UAS (target: under 20 minutes on 2 cores);
:data:`QUICK` holds the overrides of ``--quick`` (under a minute on the UAS). A TOML file sets
any subset, with one table per section, e.g.::

    [system]
    name = "pendulum"

    [error_gain]
    agent = "cmaes"
    budget = 120

Unknown keys and wrong types raise :class:`lftgym.errors.ConfigError` naming the key
(:mod:`pipeline.settings`). ``python -m pipeline --print-config`` prints the effective settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lftgym.errors import ConfigError
from pipeline import settings

SYSTEMS = ("uas", "pendulum", "duffing")


@dataclass
class SystemConfig:
    """Which system, and its operating point and sample time."""

    name: str = "uas"
    """``"uas"`` (the case study, in closed loop) or a small system ``"pendulum"`` / ``"duffing"``."""
    airspeed: float = 25.0
    """UAS trim airspeed (m/s), straight and level."""
    dt: float | None = None
    """Sample time tau (s); None: 0.02 for the UAS, 0.05 for the small systems."""
    turbulence: str = "light"
    """UAS Dryden intensity of the closed loop ("light", "moderate", "none")."""


@dataclass
class EnvelopeConfig:
    """Changes to the system's default envelope: bounds of the named variables replaced."""

    names: list[str] = field(default_factory=list)
    lower: list[float] = field(default_factory=list)
    upper: list[float] = field(default_factory=list)


@dataclass
class PNLSSConfig:
    """PNLSS estimation (eqs. (4)-(6))."""

    degree: int = 3
    samples: int = 2000
    sigma: float | str = "auto"
    sample: str = "envelope"
    """Which envelope variables the Halton samples vary: "envelope" (all) or "nonlinear"."""
    seed: int = 0


@dataclass
class LPVConfig:
    """LPV factorisation (eq. (7)) and LFT realisation (eq. (2))."""

    order: list[str] | None = None
    """Priority order; None: the paper's (u, v, w first) for the UAS, automatic for small systems."""
    local_passes: int = 2


@dataclass
class CoverageConfig:
    """Coverage data (Section VI-2): falsification runs spreading the system over the envelope."""

    agent: str = "cmaes"
    """Agent driving the Coverage env (UAS); small systems use random input trajectories."""
    budget: int = 96
    """Simulations of the search (UAS) or random runs (small systems)."""
    database: int = 48
    """Runs of the search (the largest spreads) replayed and kept in the simulation database."""
    n_segments: int = 6
    segment_steps: int = 50
    L_v: float = 0.0
    """Spread threshold: runs with V_i < L_v are rejected."""
    bins: int = 3
    """Cells per variable of the grid whose occupied cells are reported."""
    patience: int = 5
    """Runs added without a lower MD discrepancy before the selection stops (cut back to the best)."""
    selection_variables: list[str] | None = None
    """Envelope variables the selection and the MD discrepancy look at; None: the LPV model's
    scheduling parameters rho (what the CFNN reduces), or every variable if none is one."""
    initial_fraction: float = 0.25
    seed: int = 0


@dataclass
class CFNNConfig:
    """CFNN parameter reduction (eqs. (10)-(13)) with the PCA baseline beside it."""

    ms: list[int] | None = None
    """Reduced sizes; None: l-1 .. 1."""
    epochs: int = 30
    patience: int = 8
    lr: float = 1e-3
    sigma_bar: float = 1e-6
    batch_size: int = 128
    val_fraction: float = 0.2
    max_seconds: float | None = 60.0
    """Wall-clock budget of one training (s)."""
    seed: int = 0


@dataclass
class ChoiceConfig:
    """Which m to analyse: by Delta size, as the paper keeps m = 1, 2 and l."""

    max_ratio: float = 1.0
    """Keep a reduced m whose Delta size is at most ``max_ratio`` times the full LFT's."""
    include_full: bool = True
    """Also analyse m = l (the full LPV)."""
    include_linear: bool = True
    """Also analyse m = 0 (the linearised model)."""
    extra: list[int] = field(default_factory=list)
    """Reduced sizes always kept (if trained)."""


@dataclass
class ErrorGainConfig:
    """The Delta_E bound (eq. (14)): falsification with ErrorGain, Monte Carlo at the same budget."""

    agent: str = "cmaes"
    budget: int = 256
    monte_carlo: bool = True
    n_segments: int = 6
    segment_steps: int = 50
    signals: list[str] | None = None
    """Searched signals; None: the steady wind (UAS; the maneuver is not part of d) or the inputs."""
    seed: int = 0
    sandwich_budget: int = 256
    """Budget of the falsification of the nonlinear closed loop's gain ||x_bar|| / ||d||."""


@dataclass
class IQCConfig:
    """IQC analysis of the closed-loop LFT for each chosen m, with and without Delta_E."""

    solver: str = "IPM"
    """"IPM" (pipeline.iqc.ipm: the frequency route's grid SDP solved with its structure) or any
    installed cvxpy SDP solver ("SCS", "CLARABEL"; these did not finish the m >= 1 analyses of the
    UAS within 150 s)."""
    timeout_s: float | None = 600.0
    """Wall-clock limit of one analysis (s; it runs in a child process): past it the stage records
    status "timeout" and no gamma. None: no limit. The longest UAS analysis (m = 6 with Delta_E)
    took 328 s on the shared 2-core machine."""
    workers: int = 2
    """Analyses run at once, each in its own single-threaded child process (one per core)."""
    ms: list[int] | None = None
    """Which chosen m to analyse; None: all of them."""
    method: str = "frequency"
    """"frequency" (multipliers on a frequency grid, then verified on the whole unit circle) or
    "kyp" (the KYP LMI, cvxpy solvers only). On the UAS closed loop (28 states) the KYP route with
    SCS did not verify the linear loop's gamma in 160 s where the frequency route did in 50 s."""
    grid: int = 24
    """Initial frequency grid of the "frequency" method."""
    eps: float = 1e-4
    """Strictness margin of the LMIs (``pipeline.iqc.analyze``'s ``eps``). On the UAS m = 1 loop
    the frequency route needed two grid refinements with 1e-4 where 1e-6 needed four (twice the time),
    for a verified gamma within 0.1 % (133.76 against 133.68)."""
    max_rounds: int = 8
    """Grid refinements of the "frequency" method before giving up verification."""
    rate_bounds: bool = True
    """Rate-bounded SLTV multipliers (increment bounds from the data); False: D-G scalings."""
    basis_length: int = 2
    pole: float = -0.5
    banded_white: bool = False
    """Banded white noise IQC on the sensor-noise channels (UAS), as the paper. Off by default for
    time: with the IPM it lowered gamma from 89.41 to 36.91 for m = 0 (17.9 s against 0.8 s), to
    37.05 with Delta_E (156 s against 1.4 s) and from 128.8 to 68.73 for m = 1 (438 s against
    90 s). m = 6 was not run with it; at m = 1's ratio (about 5x) the full study would pass its
    20-minute target."""
    omega: float = 2.0 * math.pi / 3.0
    poles: list[float] = field(default_factory=lambda: [-0.9, 0.9])
    nonlinear_error: bool = True
    """Delta_E nonlinear (static multiplier) or LTI."""
    margin: float = 0.0
    """Relative margin added to the SLTV bounds of the data (0: the data's range)."""


@dataclass
class ReportConfig:
    plots: bool = True


@dataclass
class StudyConfig:
    """All settings of the study; one section per stage."""

    system: SystemConfig = field(default_factory=SystemConfig)
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    pnlss: PNLSSConfig = field(default_factory=PNLSSConfig)
    lpv: LPVConfig = field(default_factory=LPVConfig)
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    cfnn: CFNNConfig = field(default_factory=CFNNConfig)
    choice: ChoiceConfig = field(default_factory=ChoiceConfig)
    error_gain: ErrorGainConfig = field(default_factory=ErrorGainConfig)
    iqc: IQCConfig = field(default_factory=IQCConfig)
    report: ReportConfig = field(default_factory=ReportConfig)


#: Overrides of ``--quick``: fewer samples, budgets and epochs, shorter runs.
QUICK: dict[str, Any] = {
    "pnlss": {"samples": 600},
    "coverage": {"budget": 24, "database": 16, "n_segments": 4, "segment_steps": 25},
    "cfnn": {"ms": [2, 1], "epochs": 3, "patience": 2, "max_seconds": 10.0},
    "error_gain": {"budget": 32, "n_segments": 4, "segment_steps": 25, "sandwich_budget": 32},
    "iqc": {"ms": [0], "basis_length": 1, "grid": 12, "max_rounds": 3, "timeout_s": 45.0},
}


def load_config(path: str | Path | None = None, *, quick: bool = False,
                overrides: dict[str, Any] | None = None) -> StudyConfig:
    """The defaults, then :data:`QUICK` (with ``quick``), then the TOML file, then ``overrides``."""
    config = settings.merge(StudyConfig(), QUICK) if quick else StudyConfig()
    if path is not None:
        data = settings.read_toml(path)
        settings.from_mapping(StudyConfig, data)  # validates the file: errors name the key
        config = settings.merge(config, data)
    config = settings.merge(config, overrides or {})
    if config.system.name not in SYSTEMS:
        raise ConfigError(f"system.name must be one of {SYSTEMS}, got {config.system.name!r}")
    if config.iqc.workers < 1:
        raise ConfigError(f"iqc.workers must be at least 1, got {config.iqc.workers}")
    return config

