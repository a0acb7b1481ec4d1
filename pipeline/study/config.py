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
(:mod:`pipeline.study.settings`), and :func:`pipeline.study.validation.validate` checks every
setting in one pass before anything runs.
``python -m pipeline --print-config`` prints the effective settings (those of the study's system).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.study import settings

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
    budget: int = 192
    """Simulations of the search (UAS) or random runs (small systems)."""
    database: int | None = None
    """Runs of the search (the largest spreads) replayed and kept in the simulation database;
    None: every run of the search (the L_v rule then does the rejecting, as in Section VI-2)."""
    n_segments: int = 10
    segment_steps: int = 100
    """Segments of a run and samples per segment (UAS: 10 x 100 x 0.02 s = 20 s: time for turns,
    climbs and their transients at the searched turn rate and FPA, ``lftgym.envs.coverage``; H
    bounds the heading relative to the path, so a run may turn as far as it likes)."""
    L_v: float | None = None
    """Spread threshold: runs with V_i < L_v are rejected. None: ``L_v_fraction^2 * V_H``, with
    V_H the spread of a full-length run uniform over H
    (:func:`pipeline.coverage_data.default_min_spread`)."""
    L_v_fraction: float = 0.25
    """Size of the central box of H (a fraction of H about the operating point) that defines the
    default L_v: runs no more spread than a uniform filling of that box are rejected."""
    selection: str = "discrepancy"
    """Order in which runs are added: "discrepancy" (the lowest MD each step) or "grid" (the
    paper's uniform gridding: most empty grid cells filled); either stops when the MD discrepancy
    stops improving. The discrepancy order minimises the very metric the stopping rule watches;
    on the default UAS database it stopped at MD 1.30 (6 runs) where the grid order stopped at
    1.72 (4 runs)."""
    bins: int = 3
    """Cells per variable of the uniform grid (ordering and reported occupancy)."""
    patience: int = 5
    """Runs added without a lower MD discrepancy before the selection stops (cut back to the best)."""
    md_samples: int = 4000
    """Most samples entering the MD discrepancy (beyond it, every stride-th sample of each run)."""
    mirror: bool = True
    """UAS: also replay the lateral mirror image of each database run (``Coverage(mirror=True)``),
    so that the database spreads to both sides whichever side the search turned to."""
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
    epochs: int = 500
    """Epoch cap; training is meant to end by early stopping (the stage records ``stopped``)."""
    patience: int = 20
    """Epochs without a lower loss on the held-out runs before training stops (early stopping)."""
    lr: float = 1e-3
    sigma_bar: float = 1e-6
    batch_size: int = 128
    val_fraction: float = 0.2
    """Share of the samples held out for validation, as whole runs (flights the network has not seen)."""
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

    agent: str = "power"
    """The falsifier: "power" (the power iteration for the l2 gain with the adjoint of the
    simulator, :mod:`agents.power`), or any registered agent ("cmaes", "gradient", ...)."""
    model_seed: bool = True
    """Start the agent from the worst case of the linear loop at trim (the LFT's nominal part;
    :mod:`agents.seeding`), computed on that model and charged one simulation."""
    budget: int = 1024
    """Simulations per search (a forward run of the UAS loops with its adjoint is charged 5 on the
    compiled path, 10 on numpy), the same for Monte Carlo. A search ends earlier when its stopping
    rule holds; Table II says which did."""
    monte_carlo: bool = True
    horizon_s: float | None = None
    """Horizon of one run (s); None: 60 s for the UAS (more than five times the linear loop's
    slowest time constant, 10 s, with its 45 s worst-case period inside), 6 segments for the
    small systems."""
    segment_s: float | None = None
    """Length of one segment (s): one control point per searched signal and segment, joined
    linearly (UAS) or held (small systems); None: 5 s (UAS), 50 samples (small systems)."""
    signals: list[str] | None = None
    """Searched channels of d; None: all of them (UAS: wind, turbulence and sensor noise, 18
    channels, normalised as in :mod:`lftgym.systems.uas.closed_loop`; small systems: the inputs)."""
    pairs: list[str] = field(default_factory=lambda: ["iqc", "eom"])
    """UAS error pairs: "iqc" (the model loop the IQC analysis sees; its bound is the IQC's
    Delta_E) and "eom" (only the EOM differs; finding (ii) is judged on it). Both by default."""
    seed: int = 0
    sandwich_budget: int = 1024
    """Budget of the falsification of the nonlinear closed loop's gain ||x_bar|| / ||d||."""
    workers: int = 2
    """Searches (one per m, and the sandwich) run at once in child processes; not part of the
    stage keys, so changing it recomputes nothing."""


@dataclass
class IQCConfig:
    """IQC analysis of the closed-loop LFT for each chosen m, with and without Delta_E."""

    solver: str = "IPM"
    """"IPM" (pipeline.iqc.ipm: the frequency route's grid SDP solved with its structure) or any
    installed cvxpy SDP solver ("SCS", "CLARABEL"; these did not finish the m >= 1 analyses of the
    UAS within 150 s)."""
    timeout_s: float | None = 3600.0
    """Wall-clock limit of one analysis (s; it runs in a child process): past it the stage records
    status "timeout" and no gamma. None: no limit. The m = 6 analysis without Delta_E with the
    coupled multiplier took 368 s of one core's time, 2238 s of wall time on the shared 2-core
    machine at a load average of 10-13."""
    retry_timeouts: bool = True
    """Analyse again, on the next run, a stage whose stored outcome is a timeout; False: report the
    stored timeout (unless ``timeout_s`` was raised since). Not part of any stage's key."""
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
    pole: float = 0.9
    """Pole of the rate-bounded multipliers' basis (``pipeline.iqc.SLTV``). 0.9, near the loop's
    slow modes (its spectral radius is 0.998), where -0.5 was the default before: on the previous
    study's m = 6 model with the relative heading's bounds (without Delta_E, per-block multipliers)
    the first round's grid gamma is 131.1 against 182.7 verified with -0.5; on its m = 2 model both
    verify 5.469 / 5.471."""
    coupled: bool = True
    """Add the full-block multiplier that couples all SLTV blocks of a model (``pipeline.iqc.coupled``,
    valid for any rate) to the per-block ones; False: per-block only. It can only lower gamma: on
    the previous study's m = 6 model with the relative heading's bounds (without Delta_E, L = 2, pole
    0.9) it verified 39.27 against 182.7 per-block, in 102 interior-point iterations of about 3.6 s
    of one core (3.2 times a per-block iteration's arithmetic, 56.2 against 17.7 GFLOP); a model
    with one block is not changed. In the full default study it certified m = 6 at 26.74 without
    Delta_E (frozen lower bound 7.204) in 760 s of wall time."""
    banded_white: bool = True
    """Banded white noise IQC on the sensor-noise channels (UAS), over ``[-omega, omega]`` with
    basis poles ``poles``: the paper's setting (Section VI-4). On the full default study's models
    (normalised d, issue 13) the IQC stage took 61 s of wall time with it, two analyses at a time
    (stage times; m = 0: gamma 3.233 against 3.240 without, 6.4 s; with Delta_E 4.075 against
    4.085, 8.6 s; m = 1, 2, 6 infeasible in 16, 51 and 29 s). In the physical units of 14c1547 it
    mattered far more (m = 0: 89.41 -> 36.91), since the worst case then was slow pitch-attitude
    noise."""
    omega: float = 2.0 * math.pi / 3.0
    poles: list[float] = field(default_factory=lambda: [-0.9, 0.9])
    nonlinear_error: bool = True
    """Delta_E nonlinear (static multiplier) or LTI."""
    margin: float = 0.0
    """Relative margin added to the SLTV bounds of the data (0: the data's range)."""
    delta_e: list[str] = field(default_factory=lambda: ["eom", "iqc"])
    """The Delta_E settings of Table III, each analysed beside the analysis without Delta_E: "eom"
    (the eom pair's bound: the EOM modelling error only, the paper's setting) and "iqc" (the iqc
    pair's bound: sound for the whole nonlinear loop). Each must be among ``error_gain.pairs``."""
    frozen_points_per_axis: int = 3
    """Grid levels per parameter of the frozen lower bound beside every gamma
    (:func:`pipeline.iqc.frozen.frozen_bound`: centre, corners, the grid, then a local search)."""
    box_scales: list[float] = field(default_factory=list)
    """gamma against the size of the certified box: for each analysed m, the analysis without
    Delta_E and the frozen bound with the SLTV ranges scaled about their centres by each of these
    (in (0, 1]; 1 is the analysis of Table III), e.g. [0.25, 0.5, 0.75, 1.0]; empty: none."""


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


#: Overrides of ``--quick``: fewer samples, budgets and epochs, shorter runs. Quick is for trying
#: the whole chain (every stage, the report, the plots) in about a minute; its numbers are too
#: coarse to judge the paper's findings by.
QUICK: dict[str, Any] = {
    "pnlss": {"samples": 600},
    "coverage": {"budget": 24, "database": 16, "n_segments": 4, "segment_steps": 25},
    "cfnn": {"ms": [2, 1], "epochs": 3, "patience": 2, "max_seconds": 10.0},
    "error_gain": {"budget": 32, "horizon_s": 10.0, "segment_s": 2.5, "sandwich_budget": 32},
    "iqc": {"ms": [0], "basis_length": 1, "grid": 12, "max_rounds": 3, "timeout_s": 45.0},
}

#: What ``--quick`` changes on top of :data:`QUICK` for a system: the small systems have l = 1
#: (nothing to reduce) and analyses of a fraction of a second, so every m is analysed.
QUICK_SYSTEM: dict[str, dict[str, Any]] = {
    "pendulum": {"cfnn": {"ms": None}, "iqc": {"ms": None}},
    "duffing": {"cfnn": {"ms": None}, "iqc": {"ms": None}},
}


#: settings that only the UAS case uses (the small systems have no closed loop, no coverage search
#: and no sensor-noise channels): left out of the printed settings of a small system
UAS_ONLY = ("system.airspeed", "system.turbulence", "coverage.agent", "coverage.database", "coverage.mirror",
            "iqc.banded_white", "iqc.omega", "iqc.poles")


def config_toml(config: StudyConfig) -> str:
    """The effective settings as TOML, those of the study's system only (:data:`UAS_ONLY`)."""
    if config.system.name == "uas":
        return settings.to_toml(config)
    return (f"# settings of the UAS case only, without effect on {config.system.name}, left out: "
            f"{', '.join(UAS_ONLY)}\n" + settings.to_toml(config, omit=UAS_ONLY))


def load_config(path: str | Path | None = None, *, quick: bool = False,
                overrides: dict[str, Any] | None = None) -> StudyConfig:
    """The defaults, then :data:`QUICK` (with ``quick``), then the TOML file, then ``overrides``.

    With ``quick``, :data:`QUICK_SYSTEM` of the system named by the file or the overrides is
    applied after :data:`QUICK`. The result is checked by :func:`pipeline.study.validation.validate`.
    """
    data: dict[str, Any] = {}
    if path is not None:
        data = settings.read_toml(path)
        settings.from_mapping(StudyConfig, data)  # validates the file: errors name the key
    config = StudyConfig()
    if quick:
        name = settings.merge(settings.merge(config, data), overrides or {}).system.name
        config = settings.merge(settings.merge(config, QUICK), QUICK_SYSTEM.get(name, {}))
    config = settings.merge(settings.merge(config, data), overrides or {})
    from pipeline.study.validation import validate
    validate(config)
    return config
