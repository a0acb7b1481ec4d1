"""The study's report: ``report.md`` (for a reader), ``report.json`` (every number) and PNG plots.

Analogues of the paper's tables: I (CFNN losses per m with PCA beside, Delta sizes, times),
II (the Delta_E bound per m for both error pairs: falsification against Monte Carlo at the same
budget, with the runs that were not valid witnesses), III (IQC gamma without Delta_E and with each
pair's bound per m, each beside its frozen lower bound, :mod:`pipeline.study.trade_off`), gamma
against the size of the certified box (with ``iqc.box_scales``), the sandwich (falsified lower bound of the nonlinear loop's gain against gamma), and the
findings of the paper checked on this run's numbers (:mod:`pipeline.study.findings`, under
``findings`` in the JSON). Every number comes from the run's stages (computed or loaded from the
cache); nothing is filled in.

The two error pairs of ``res["error_gain"][m]`` (see DESIGN.md, "The worst-case search"):
``"iqc"`` (the model loop is what the IQC analysis sees; with its bound the nonlinear loop lies
inside the LFT) and ``"eom"`` (the loops differ only in the EOM, the paper's Delta_E; finding (ii)
is judged on it). Table III is analysed with each.
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any

from agents.base import jsonable
from pipeline.study.config import StudyConfig, load_config
from pipeline.study.findings import FINDING_NAMES, findings
from pipeline.study.plots import write_plots
from pipeline.study.results import ms_text, pairs_of, sig4
from pipeline.study.trade_off import box_curve, table_iii

#: the performance output the gains are measured on
OUTPUT = "the performance output (x_bar on the UAS, y on a small system)"


def _output(res: dict) -> str:
    """The name of the performance output of this run's system."""
    return "x_bar" if res["system"] == "uas" else "y"


GLOSSARY = (
    ("d", "the disturbance, normalised: each channel in units of its physical intensity; every gain "
          "below is from d"),
    ("H", "the envelope: the box of flight variables the models are valid in; a falsification run that "
          "leaves it counts only up to there (its valid prefix is still a witness)"),
    ("rho, l", "the LPV model's scheduling parameters (variables of the state and input) and their number"),
    ("mu, m", "the m < l reduced parameters of the CFNN (rho ~ rho_hat(mu)); m = 0 is the linearised "
              "model, m = l the full LPV model"),
    ("T_L, V_L", "the training and validation losses of a reduction: the data term of eq. (13), the mean "
                 "squared error of the model's state and output when rho is replaced by its reconstruction "
                 "rho_hat, on the training runs and on whole runs held out"),
    ("PCA", "the linear reduction the CFNN starts from: rho projected onto its m principal directions, "
            "through the operating point, so that (like the CFNN) it is exact at trim: rho_hat = 0 there "
            "and the reduced model equals the linearisation; the affine PCA projects through the data's "
            "mean instead and is not exact at trim"),
    ("V_i, L_v", "the spread of coverage run i (its squared normalised state deviations summed over its "
                 "samples inside H) and the threshold below which a run is rejected"),
    ("MD discrepancy", "mixture discrepancy of the selected samples in the unit cube of the selection "
                       "variables: lower is more uniform"),
    ("Delta_E", "the error between the nonlinear system and the model with m parameters, bounded by "
                "max ||delta y|| / ||d|| found by falsification (eq. (14)): a lower bound of its gain"),
    ("gamma", f"the IQC analysis' certified upper bound of the loop's l2 gain from d to {OUTPUT}; its "
              "certificate is checked on the whole unit circle before it is reported"),
)


def _s(v: Any) -> str:
    """Seconds to one decimal ("-" for a missing one)."""
    return "-" if v is None else f"{float(v):.1f}"


def _invalid_text(inv: dict | None) -> str:
    """``3 (2 left H, 1 rho/mu out of the IQC bounds)``; ``0``; ``-`` when not recorded."""
    if inv is None:
        return "-"
    parts = [f"{inv.get(k, 0)} {label}" for k, label in
             (("left_envelope", "left H"), ("scheduling", "rho/mu out of the IQC bounds"),
              ("diverged", "diverged")) if inv.get(k, 0)]
    return f"{inv['total']}" + (f" ({', '.join(parts)})" if parts else "")


# ---------------------------------------------------------------------------------------- markdown
def _changed(config: StudyConfig, base: StudyConfig) -> list[str]:
    """Dotted names of the settings where ``config`` differs from ``base``."""
    def walk(a: Any, b: Any, prefix: str) -> list[str]:
        if is_dataclass(a):
            return [k for f in fields(a) for k in walk(getattr(a, f.name), getattr(b, f.name),
                                                        f"{prefix}.{f.name}" if prefix else f.name)]
        return [] if a == b else [prefix]
    return walk(config, base, "")


def configuration(config: StudyConfig, quick: bool | None = None,
                  config_file: str | Path | None = None) -> dict[str, Any]:
    """Which configuration ran: ``{"name": "quick" | "full", "changed": [...], "file": ...}``.

    ``quick`` None: the one of the two presets (for this system) with fewer changed settings.
    """
    system = {"system": {"name": config.system.name}}
    presets = {"quick": load_config(quick=True, overrides=system), "full": load_config(overrides=system)}
    if quick is None:
        quick = len(_changed(config, presets["quick"])) < len(_changed(config, presets["full"]))
    name = "quick" if quick else "full"
    return {"name": name, "changed": _changed(config, presets[name]),
            "file": None if config_file is None else str(config_file)}


def _header(res: dict, run: dict) -> list[str]:
    if run["name"] == "quick":
        what = ("**Quick configuration** (`python -m pipeline --quick`): every stage at small budgets, to try the "
                "chain end to end in a few minutes. Its numbers are too coarse to judge the paper's findings "
                "by; the full study (`python -m pipeline`) is the one to read them from.")
    else:
        what = "**Full configuration** (`python -m pipeline`): the study's default settings."
    src = (f" Settings file: `{run['file']}`." if run["file"] else " No settings file.")
    changed = (f" Settings changed from the {run['name']} preset: {', '.join(run['changed'])}."
               if run["changed"] else f" No setting changed from the {run['name']} preset.")
    return [f"# Case study report: {res['system']}", "", what + src + changed, "",
            "The effective settings are under `settings` in `report.json`, which holds every number of this "
            "report (`python -m pipeline` also writes them to `settings.toml` beside this file).", ""]


def _glossary() -> list[str]:
    return ["## Symbols", ""] + [f"- **{k}**: {v}." for k, v in GLOSSARY] + [""]


def _markdown(res: dict, found: dict, plots: list[str], run: dict, config: StudyConfig) -> str:
    cov = res["coverage"]
    L = _header(res, run)
    L += ["## Findings", ""]
    for key, item in found.items():
        L.append(f"- {FINDING_NAMES[key]}: {item['text']}.")
    L += [""] + _glossary()
    disc = cov["discrepancy"][-1] if cov["discrepancy"] else None
    L += ["## Model", "",
          f"Sample time {sig4(res['dt'])} s. The LPV model has l = {len(res['lpv']['params'])} scheduling "
          f"parameter{'' if len(res['lpv']['params']) == 1 else 's'} rho = {', '.join(res['lpv']['params'])} "
          f"(priority order {', '.join(res['lpv']['order'])}); "
          f"the full LFT's Delta has size {res['lft']['delta_size']} (blocks "
          f"{', '.join(f'{k}: {v}' for k, v in res['lft']['block_sizes'].items())}).", "",
          f"Coverage data: {cov['method']}, {cov['n_runs']} runs in the database, {cov['rejected']} rejected "
          f"(V_i < L_v), {len(cov['selected'])} selected with {cov['n_samples']} samples "
          f"(MD discrepancy {sig4(disc)} over {', '.join(cov.get('selection_variables', []))}).", ""]
    L += _coverage_lines(cov, res.get("models", {}))
    L += _table_i(res)
    ch = res["choice"]
    analysed = sorted({int(k.split("-")[0]) for k in res["iqc"]})
    not_analysed = [m for m in ch["chosen"] if m not in analysed]
    L += ["", f"Chosen models: m = {', '.join(map(str, ch['chosen']))}: the linearised model (m = 0), the full "
          f"LPV model (m = l) and the reductions whose Delta is no larger than "
          f"{'the' if ch['rule']['max_ratio'] == 1 else sig4(ch['rule']['max_ratio']) + ' times the'} full LFT's "
          f"({ch['full_delta_size']}; choice.max_ratio). Each gets a Delta_E bound (Table II); the IQC analysis "
          f"(Table III) ran for {ms_text(analysed) if analysed else 'none of them'}"
          + (f", not for {ms_text(not_analysed)} (the setting iqc.ms limits it)" if not_analysed else "")
          + f".{_not_chosen(config, ch['chosen'])}", ""]
    L += _table_ii(res) + table_iii(res) + box_curve(res) + _sandwich(res, found) + _disturbance(res)
    L += ["## Stage times", "", "Seconds of the original computation, also when served from the cache.", "",
          "| stage | seconds | from the cache |", "|---|---|---|"]
    for name, st in res["stages"].items():
        limited = " (reached its time limit)" if st.get("time_limited") else ""
        seconds = "-" if st.get("seconds") is None else f"{st['seconds']:.2f}"
        L.append(f"| {name} | {seconds}{limited} | {'yes' if st['from_cache'] else 'no'} |")
    if plots:
        L += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(L) + "\n"


def _table_i(res: dict) -> list[str]:
    """Table I: the CFNN against the PCA it starts from and the affine PCA, with a sentence on them."""
    L = ["## Table I: CFNN reduction (losses: the data term of eq. (13))", ""]
    if not res["cfnn"]:
        return L + [f"No reduction: the LPV model has l = {len(res['lpv']['params'])} parameter(s)."]
    L += ["| m | T_L | V_L | PCA T_L | PCA V_L | affine PCA V_L | Delta size | PCA Delta size "
          "| epochs (best; ended by) | time s |", "|---|---|---|---|---|---|---|---|---|---|"]
    rows = sorted(res["cfnn"], key=lambda r: -r["m"])
    for r in rows:
        L.append(f"| {r['m']} | {sig4(r['train_loss'])} | {sig4(r['val_loss'])} | {sig4(r['pca_train_loss'])} "
                 f"| {sig4(r['pca_val_loss'])} | {sig4(r.get('affine_pca_val_loss'))} | {sig4(r['delta_size'])} "
                 f"| {sig4(r['pca_delta_size'])} | {r['epochs']} ({sig4(r.get('best_epoch'))}; "
                 f"{r.get('stopped', '-')}) | {_s(r['seconds'])} |")
    better = [r for r in rows if r["val_loss"] < r["pca_val_loss"] * (1 - 1e-6)]
    same = [r["m"] for r in rows if r not in better]
    text = ("The CFNN starts from the PCA reduction and keeps its best validation epoch, so its V_L is at "
            "most PCA's. " + (f"Training lowered it at {ms_text(r['m'] for r in better)} (by "
                              + ", ".join(f"{sig4(100 * (1 - r['val_loss'] / r['pca_val_loss']))} %" for r in better)
                              + ")" if better else "Training did not lower it at any m")
            + (f"; at {ms_text(same)} no epoch beat the start, so the CFNN is the PCA reduction there" if same else "")
            + ".")
    affine = [r for r in rows if r.get("affine_pca_val_loss") is not None
              and r["affine_pca_val_loss"] < r["val_loss"] * (1 - 1e-6)]
    if affine:
        text += (f" The affine PCA reaches a lower V_L at {ms_text(r['m'] for r in affine)}: it may shift rho_hat by "
                 "the data's mean, which a reduction exact at trim cannot; that is what exactness at trim costs "
                 "on these data.")
    return L + ["", text]


def _not_chosen(config: StudyConfig, chosen: list[int]) -> str:
    """The sentence for the m of ``iqc.ms`` that were not chosen (hence not analysed), if any."""
    missing = sorted(set(config.iqc.ms or ()) - set(chosen))
    return (f" iqc.ms also names {ms_text(missing)}, which are not among the chosen models: not analysed."
            if missing else "")


def _table_ii(res: dict) -> list[str]:
    errors = res["error_gain"]
    L = ["## Table II: Delta_E bound, max ||delta y|| / ||d|| (eq. (14))", "",
         "Two error pairs per m: **eom**, where the nonlinear and the model loop differ only in the EOM "
         "(on the UAS they share the aerodynamics, propulsion, actuators, wind and sensors; the paper's "
         "Delta_E; finding (ii) is judged on it), and **iqc**, where the model loop is what the IQC analysis "
         "sees (with its bound the nonlinear loop lies inside the LFT). Table III is analysed with each. Bounds are over valid runs and prefixes only: a run "
         "that left H, whose parameters left the IQC's bounds, or that diverged is cut short there and "
         "counts only up to its last valid sample.", "",
         "| m | Delta size | pair | falsification | Monte Carlo | budget | falsification ended | runs cut short "
         "(falsification / MC) | time s (falsification / MC) |",
         "|---|---|---|---|---|---|---|---|---|"]
    agent = None
    for m in sorted(errors):
        for pair in pairs_of(errors):
            e = errors[m][pair]
            agent = e["agent"] + (" started from the worst case of the linear loop at trim (model seeding)"
                                  if e.get("model_seed") else "")
            same = f" (= {e['same_as']})" if e.get("same_as") else ""
            L.append(f"| {m} | {res['models'][m]['delta_size']} | {pair}{same} | {sig4(e['agent_bound'])} "
                     f"| {sig4(e.get('mc_bound'))} | {e['budget']} | {_ended(e)} "
                     f"| {_invalid_text(e.get('agent_invalid'))} / "
                     f"{_invalid_text(e.get('mc_invalid'))} | {_s(e.get('agent_seconds'))} / "
                     f"{_s(e.get('mc_seconds'))} |")
    L += ["", f"Falsifier: {agent or '-'}; the IQC analyses use the larger of the two bounds of each pair."
          + (" A pair marked (= iqc) repeats the iqc pair: this system has no subsystems beside its EOM, so "
             "the two pairs are one."
             if any(e.get("same_as") for entry in errors.values() for e in entry.values()) else ""), ""]
    return L


def _ended(entry: dict) -> str:
    """How a Table II falsification ended, with the simulations it used: "converged, 87",
    "budget, 128" (its stopping rule did not hold), "no rule, 128" (an agent without one), "-"
    for a result stored before searches recorded it."""
    if "agent_converged" not in entry:
        return "-"
    converged = entry["agent_converged"]
    word = "no rule" if converged is None else "converged" if converged else "budget"
    return f"{word}, {entry['agent_simulations']}"


def _sandwich(res: dict, found: dict) -> list[str]:
    s = res["sandwich"]
    item = found["v_sandwich_falsified_gain_below_gamma"]
    horizon = f" over a horizon of {sig4(s['horizon_s'])} s" if s.get("horizon_s") is not None else ""
    invalid = s.get("invalid")
    excluded = ("" if invalid is None else " (none cut short)" if not invalid["total"] else
                f" ({_invalid_text(invalid)} of them cut short, counted up to their last valid sample)")
    z = _output(res)
    L = [f"## Sandwich: the nonlinear loop's gain from d to {z}", "",
         f"{s['agent']}{' (model-seeded)' if s.get('model_seed') else ''} searched d{horizon} in {s['n_simulations']} simulations{excluded}"
         f"{_sandwich_stop(s)} and found the "
         f"ratio ||{z}|| / ||d|| = {sig4(s['gain'])}: a lower bound of the nonlinear loop's gain. The IQC gamma "
         "with the iqc pair's Delta_E is an upper bound, so the true gain lies between the two.", ""]
    if item["ratio"]:
        L += ["| m | lower bound (falsified) | gamma with the iqc pair's Delta_E | ratio | upper / lower |", "|---|---|---|---|---|"]
        for m, r in item["ratio"].items():
            L.append(f"| {m} | {sig4(s['gain'])} | {sig4(item['gamma_with_error'][m])} | {sig4(r)} "
                     f"| {sig4(1 / r) if r > 0 else '-'} |")
        L += ["", "A ratio near 1 pins the gain down; a small ratio leaves a gap that this run cannot "
              "attribute: the search may not have found the worst disturbance, the IQC bound may be "
              "conservative, or both.", ""]
    else:
        L += ["No gamma with the iqc pair's Delta_E was verified, so the gain has no upper bound in this run.", ""]
    return L


def _sandwich_stop(s: dict) -> str:
    """", converged" / ", stopped on its budget (not converged)" for the sandwich's search."""
    if s.get("converged") is None:
        return ""
    return ", converged," if s["converged"] else ", stopped on its budget (not converged),"


def _disturbance(res: dict) -> list[str]:
    dist = res.get("disturbance")
    if not dist:
        return []
    L = ["## The disturbance d", "", "Each channel of d in units of its physical intensity:", "",
         "| channel | unit | scale |", "|---|---|---|"]
    for name, unit, scale in zip(dist["channels"], dist["units"], dist["scale"]):
        L.append(f"| {name} | {unit} | {sig4(scale)} |")
    if dist.get("hinf_by_group"):
        before = dist.get("hinf_by_group_physical", {})
        L += ["", "H-inf norm of the linear loop from each group of channels of d to x_bar, with d in the "
              "normalised units above, and for comparison with d in physical units (sensor noise in the units "
              "of the measured states, rad/s, m/s, rad and m; turbulence per unit variance of its held "
              "samples). Normalised, the groups are comparable: a unit of each is a typical intensity. In "
              "physical units the gain from the sensor noise looks large only because a metre or a radian of "
              "noise is far beyond its sigma:", "",
              "| group | H-inf norm (normalised d) | H-inf norm (physical units) |", "|---|---|---|"]
        L += [f"| {g} | {sig4(v)} | {sig4(before[g]) if g in before else '-'} |" for g, v in dist["hinf_by_group"].items()]
    return L + [""]


def _coverage_lines(cov: dict, models: dict) -> list[str]:
    """How much of H the selected data span, the rate check, and the SLTV bounds given to the IQC."""
    L = []
    if cov.get("range_fraction"):
        L += ["Share of each selection variable's envelope range spanned by the selected samples: "
              + ", ".join(f"{v} {sig4(f)}" for v, f in cov["range_fraction"].items()) + ".", ""]
    for v, check in (cov.get("rate_check") or {}).items():
        L += [f"Largest increment of {v} per sample over consecutive samples of the selected runs: "
              f"{sig4(check['rate'])} rad, against what the kinematics give over one sample, max |p| dt = "
              f"{sig4(check['p_max_dt'])} and max |{v}'| dt = {sig4(check['phi_dot_max_dt'])} (a check that the "
              "rate bound given to the IQC is a physical one).", ""]
    rows = [(m, name, b) for m, entry in sorted(models.items(), key=lambda kv: int(kv[0]))
            for name, b in entry.get("bounds", {}).items()]
    if rows:
        L += ["SLTV descriptions given to the IQC (range and largest increment per sample, from "
              "consecutive samples of the selected runs):", "",
              "| m | parameter | lower | upper | rate |", "|---|---|---|---|---|"]
        L += [f"| {m} | {name} | {sig4(b['range'][0])} | {sig4(b['range'][1])} | {sig4(b['rate'])} |" for m, name, b in rows]
        L += [""]
    return L


# ---------------------------------------------------------------------------------------- files
def write_report(res: dict, config: StudyConfig, out: str | Path, *, quick: bool | None = None,
                 config_file: str | Path | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``report.json`` and (with ``config.report.plots``) the PNG plots.

    Parameters
    ----------
    res : dict
        The results of :meth:`pipeline.study.study.Study.run`.
    config : StudyConfig
        The settings of the run (stored in the JSON; the header names the configuration).
    out : path
        The output folder.
    quick : bool, optional
        Whether ``--quick`` ran; None: inferred (see :func:`configuration`).
    config_file : path, optional
        The settings file of the run, named in the header.

    Returns
    -------
    dict
        ``{"md": path, "json": path}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    found = findings(res)
    run = configuration(config, quick, config_file)
    plots = write_plots(res, out) if config.report.plots else []
    coverage = {k: v for k, v in res["coverage"].items() if k != "unit_samples"}
    payload = {**{k: v for k, v in res.items() if k != "coverage"}, "coverage": coverage,
               "configuration": run, "settings": asdict(config), "findings": found, "plots": plots}
    paths = {"json": out / "report.json", "md": out / "report.md"}
    paths["json"].write_text(json.dumps(jsonable(payload, infinity="inf"), indent=1))
    paths["md"].write_text(_markdown(res, found, plots, run, config))
    return paths

