"""What the study's settings ask of the machine's memory, estimated before anything runs.

Each estimate is the size of the largest arrays a stage holds at once, from the settings alone
(the system's sizes where they matter), so that a budget or size that would need gigabytes is
refused in one line instead of swapping or being killed hours in. The estimates are of the
arrays' bytes (float64), times a stated allowance for copies; ``python -m
pipeline.study.resources`` prints them beside the measured peak memory of the stages.

- PNLSS (eq. (5)): per state equation, the monomial matrix of ``pnlss.samples`` rows and up to
  ``C(k + p, p)`` columns (``k`` variables entering nonlinearly, degree ``p``), which the square-root
  lasso holds in several copies (:data:`PNLSS_COPIES`).
- Coverage data: every sample of every run kept in the database, ``[x_bar; u_bar]`` and its step
  (UAS: ``coverage.database`` runs, or all ``coverage.budget``, twice with ``coverage.mirror``;
  small systems: ``coverage.budget`` runs), in :data:`COVERAGE_COPIES` copies while replayed.
- Delta_E searches: :data:`SEARCH_BYTES_PER_STEP` per sample of the horizon for one search
  (what the power iteration keeps of its runs and their adjoints), in ``error_gain.workers``
  child processes.
- IQC (frequency route): one complex LMI of :data:`IQC_LMI_DIM` rows per point of the frequency
  grid, ``iqc.grid`` points and at most as many again in each of the ``iqc.max_rounds``
  refinements, in ``iqc.workers`` child processes.
"""

from __future__ import annotations

from math import comb

from lftgym._checks import available_memory
from lftgym.errors import ConfigError

#: copies of the PNLSS regression matrix held at once (scaled copy, cvxpy's and the solver's data)
PNLSS_COPIES = 6
#: copies of the coverage samples while the database is replayed (samples, envelope points, unit cube)
COVERAGE_COPIES = 4
#: bytes per sample of the horizon that one Delta_E search holds at its peak: the power search
#: (12 simulations) grew the peak memory by 652 MB over a 20000-sample horizon on the UAS iqc pair,
#: 34 kB a sample (``python -m pipeline.study.resources``; its PNLSS fit of 40000 samples grew it by
#: 337 MB against the estimate's 504 MB)
SEARCH_BYTES_PER_STEP = 40_000
#: rows of the largest closed-loop LMI of the UAS study (88 at m = 6 in the full study), rounded up
IQC_LMI_DIM = 128
#: share of the available memory a study may plan to use
USABLE_SHARE = 0.8


def _uas(config) -> bool:
    return config.system.name == "uas"


def _dt(config) -> float:
    return config.system.dt if config.system.dt is not None else (0.02 if _uas(config) else 0.05)


def estimates(config, *, n_nonlinear: int | None = None, n_variables: int | None = None) -> dict[str, tuple[str, float]]:
    """Estimated peak bytes of each heavy stage: ``{stage: (settings that set it, bytes)}``.

    Parameters
    ----------
    config : StudyConfig
    n_nonlinear : int, optional
        Variables entering the system nonlinearly (sets the PNLSS library size); default: all
        ``n_variables``.
    n_variables : int, optional
        ``n + nu`` of the system; default: the UAS's 18 or the small systems' 3.
    """
    n_z = n_variables if n_variables is not None else (18 if _uas(config) else 3)
    k = n_nonlinear if n_nonlinear is not None else n_z
    p, cov, eg, iqc = config.pnlss, config.coverage, config.error_gain, config.iqc
    out = {"pnlss": ("pnlss.samples, pnlss.degree",
                     8.0 * PNLSS_COPIES * p.samples * 1.25 * comb(k + p.degree, p.degree))}
    steps = cov.n_segments * cov.segment_steps
    runs = cov.budget if not _uas(config) or cov.database is None else min(cov.database, cov.budget)
    runs *= 2 if _uas(config) and cov.mirror else 1
    out["coverage"] = ("coverage.budget, coverage.database, coverage.n_segments, coverage.segment_steps",
                       8.0 * COVERAGE_COPIES * runs * steps * (n_z + 1))
    dt = _dt(config)
    horizon = eg.horizon_s if eg.horizon_s is not None else (60.0 if _uas(config) else 300 * dt)
    out["error_gain"] = ("error_gain.horizon_s, system.dt, error_gain.workers",
                         float(eg.workers) * SEARCH_BYTES_PER_STEP * horizon / dt)
    if iqc.method == "frequency":
        points = iqc.grid * (1 + iqc.max_rounds)
        out["iqc"] = ("iqc.grid, iqc.max_rounds, iqc.workers", float(iqc.workers) * points * 16.0 * IQC_LMI_DIM ** 2)
    return out


def check_memory(config, *, n_nonlinear: int | None = None, n_variables: int | None = None,
                 available: int | None = None, labels: dict[str, str] | None = None) -> None:
    """Refuse settings whose estimated memory (:func:`estimates`) exceeds what the machine has.

    ``labels`` renames settings in the message (a command's options: ``{"pnlss.samples": "--samples"}``).

    Raises
    ------
    ConfigError
        Naming the settings of the first stage over :data:`USABLE_SHARE` of the available memory,
        with the estimate.
    """
    free = available_memory() if available is None else available
    if free is None:                # unknown: no limit
        return
    limit = USABLE_SHARE * free
    for stage, (keys, need) in estimates(config, n_nonlinear=n_nonlinear, n_variables=n_variables).items():
        if need > limit:
            for key, label in (labels or {}).items():
                keys = keys.replace(key, label)
            raise ConfigError(f"the {stage} stage would need about {need / 2**30:.3g} GB of memory ({keys}), "
                              f"more than the {limit / 2**30:.3g} GB this machine can give it; lower those "
                              "settings")


def _peak_growth(work) -> float:
    """Bytes by which ``work()`` raised this process's peak memory (Linux ``ru_maxrss``)."""
    import resource
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    work()
    return 1024.0 * (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)


def main(argv: list[str] | None = None) -> int:
    """Measure the peak memory of a PNLSS fit and of one Delta_E search beside their estimates."""
    import argparse

    import agents
    from pipeline.pnlss import PNLSS
    from pipeline.structure import detect_structure
    from pipeline.study.cases import make_case
    from pipeline.study.config import load_config
    parser = argparse.ArgumentParser(prog="python -m pipeline.study.resources", description=main.__doc__)
    parser.add_argument("--system", default="uas", choices=("uas", "pendulum", "duffing"))
    parser.add_argument("--samples", type=int, default=40000, help="PNLSS samples (default 40000)")
    parser.add_argument("--horizon", type=float, default=400.0, help="search horizon in s (default 400)")
    parser.add_argument("--budget", type=int, default=12, help="simulations of the power search (default 12)")
    args = parser.parse_args(argv)
    config = load_config(quick=True, overrides={"system": {"name": args.system},
                                                "pnlss": {"samples": args.samples},
                                                "error_gain": {"horizon_s": args.horizon, "workers": 1}})
    case = make_case(config)
    nonlinear = detect_structure(case.system, case.envelope, case.x0, case.u0).nonlinear_variables()
    guess = estimates(config, n_nonlinear=len(nonlinear), n_variables=len(case.system.variable_names))
    fit = PNLSS(dt=case.dt, degree=config.pnlss.degree, n_samples=args.samples)
    pnlss = _peak_growth(lambda: fit.fit(case.system, case.envelope, case.x0, case.u0))
    env = case.error_env("linear", config.error_gain)
    search = _peak_growth(lambda: agents.make("power").run(env, budget=args.budget, seed=0))
    print(f"{args.system}: PNLSS with {args.samples} samples: peak grew by {pnlss / 2**20:.0f} MB, estimate "
          f"{guess['pnlss'][1] / 2**20:.0f} MB; power search ({args.budget} simulations) over {env.horizon} "
          f"samples: peak grew by {search / 2**20:.0f} MB ({search / env.horizon:.0f} bytes a sample), "
          f"estimate {guess['error_gain'][1] / 2**20:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
