"""The study's report: ``report.md`` (for a reader), ``report.json`` (every number) and PNG plots.

Analogues of the paper's tables: I (CFNN losses per m with PCA beside, Delta sizes, times),
II (the Delta_E bound per m for both error pairs: falsification against Monte Carlo at the same
budget, with the runs that were not valid witnesses), III (IQC gamma with and without Delta_E per
m), the sandwich (falsified lower bound of the nonlinear loop's gain against gamma), and the
findings of the paper checked on this run's numbers: under ``findings`` in the JSON, each with
``holds`` (true / false, or null when this run has too few numbers to check it), ``text`` (the
sentence of report.md, with the reason where it does not hold) and the numbers behind it. Every
number comes from the run's stages (computed or loaded from the cache); nothing is filled in.

The two error pairs of ``res["error_gain"][m]`` (see DESIGN.md, "The worst-case search"):
``"iqc"`` (the model loop is what the IQC analysis sees; its bound is the Delta_E of the IQC) and
``"eom"`` (the loops differ only in the EOM; finding (ii) is judged on it).
"""

from __future__ import annotations

import json
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.base import jsonable
from pipeline.study.config import StudyConfig, load_config
from pipeline.study.plots import write_plots
from pipeline.study.results import bound, iqc_entry, pairs_of, sig4

#: relative tolerance of the comparisons in the findings (solver accuracy)
RTOL = 1e-6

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
    ("T_L, V_L", "the CFNN's training and validation losses: the data term of eq. (13), the mean squared "
                 "error of the reconstructed rho"),
    ("V_i, L_v", "the spread of coverage run i (its squared normalised state deviations summed over its "
                 "samples inside H) and the threshold below which a run is rejected"),
    ("MD discrepancy", "mixture discrepancy of the selected samples in the unit cube of the selection "
                       "variables: lower is more uniform"),
    ("Delta_E", "the error between the nonlinear system and the model with m parameters, bounded by "
                "max ||delta y|| / ||d|| found by falsification (eq. (14)): a lower bound of its gain"),
    ("gamma", f"the IQC analysis' certified upper bound of the loop's l2 gain from d to {OUTPUT}; its "
              "certificate is checked on the whole unit circle before it is reported"),
)


def _judged(errors: dict) -> str:
    """The pair findings (ii) and (iii) are judged on: "eom" where every m has it, else "iqc"."""
    return "eom" if errors and all("eom" in e for e in errors.values()) else "iqc"


def _s(v: Any) -> str:
    """Seconds to one decimal ("-" for a missing one)."""
    return "-" if v is None else f"{float(v):.1f}"


def _ms(values) -> str:
    values = list(values)
    return "m = " + ", ".join(str(m) for m in values) if values else "no m"


def _invalid_text(inv: dict | None) -> str:
    """``3 (2 left H, 1 rho/mu out of the IQC bounds)``; ``0``; ``-`` when not recorded."""
    if inv is None:
        return "-"
    parts = [f"{inv.get(k, 0)} {label}" for k, label in
             (("left_envelope", "left H"), ("scheduling", "rho/mu out of the IQC bounds"),
              ("diverged", "diverged")) if inv.get(k, 0)]
    return f"{inv['total']}" + (f" ({', '.join(parts)})" if parts else "")


# ---------------------------------------------------------------------------------------- findings
def _finding_i(res: dict) -> dict:
    rows = sorted(res["cfnn"], key=lambda r: r["m"])
    t_l = {r["m"]: r["train_loss"] for r in rows}
    listing = ", ".join(f"{sig4(r['train_loss'])} at m = {r['m']}" for r in rows)
    if len(rows) < 2:
        return {"holds": None, "T_L": t_l,
                "reason": f"{len(rows)} reduced size(s) trained (the LPV model has l = "
                          f"{len(res['lpv']['params'])}); two are needed",
                "text": f"not checked: {len(rows)} reduced size(s) trained (l = {len(res['lpv']['params'])})"
                        + (f"; T_L = {listing}" if rows else "")}
    bad = [(a, b) for a, b in zip(rows, rows[1:]) if a["train_loss"] < b["train_loss"] * (1 - RTOL)]
    if not bad:
        return {"holds": True, "T_L": t_l, "text": f"holds: T_L = {listing}"}
    why = "; ".join(f"T_L at m = {a['m']} ({sig4(a['train_loss'])}) is below T_L at m = {b['m']} "
                    f"({sig4(b['train_loss'])})" for a, b in bad)
    cut = [r["m"] for r in rows if r.get("stopped") in ("epochs", "time")]
    reason = (f"the training at {_ms(cut)} ended at its epoch or time limit (cfnn.epochs, cfnn.max_seconds), "
              "not by early stopping, so its loss is not the converged one"
              if cut else "each training is one local optimum of eq. (13), from one seed")
    return {"holds": False, "T_L": t_l, "reason": reason, "text": f"does not hold: {why}; {reason}"}


def _finding_ii(res: dict) -> dict:
    errors = res["error_gain"]
    ms = sorted(errors)
    pair = _judged(errors)
    bounds = {m: bound(errors[m][pair]) for m in ms}
    listing = ", ".join(f"{sig4(bounds[m])} at m = {m}" for m in ms)
    if len(ms) < 2:
        return {"holds": None, "bound": bounds, "reason": "fewer than two m", "text": "not checked: fewer than two m"}
    bad = [(a, b) for a, b in zip(ms, ms[1:]) if bounds[a] < bounds[b] * (1 - RTOL)]
    if not bad:
        return {"holds": True, "bound": bounds, "pair": pair,
                "text": f"holds ({pair} pair; the larger of the two searches' bounds): {listing}"}
    budget = errors[ms[0]][pair]["budget"]
    why = "; ".join(f"at m = {b} it is {sig4(bounds[b])}, above {sig4(bounds[a])} at m = {a}" for a, b in bad)
    invalid = {m: errors[m][pair].get("agent_invalid", {}).get("total", 0) for m in ms}
    reason = (f"each bound is the largest ratio found in {budget} simulations per search (a lower bound of "
              "the true gain of Delta_E), so a search that falls short at the smaller m, or a true gain that "
              "does not fall with m, gives this order")
    if any(invalid.values()):
        reason += f"; of the {budget} runs of {errors[ms[0]][pair]['agent']}, these were cut short at the edge of H " \
                  "or of the scheduling bounds (counted only up to there): " + ", ".join(
                      f"{invalid[m]} at m = {m}" for m in ms if invalid[m])
    return {"holds": False, "bound": bounds, "pair": pair, "violations": [[a, b] for a, b in bad], "reason": reason,
            "text": f"does not hold ({pair} pair; the larger of the two searches' bounds): {listing}; {why}; "
                    f"{reason}"}


def _finding_iii(res: dict) -> dict:
    errors = res["error_gain"]
    ms = sorted(errors)
    pair = _judged(errors)
    per_m = {m: {"falsification": errors[m][pair]["agent_bound"], "monte_carlo": errors[m][pair].get("mc_bound"),
                 "budget": errors[m][pair]["budget"]} for m in ms}
    iqc_pair = {m: {"falsification": errors[m]["iqc"]["agent_bound"],
                    "monte_carlo": errors[m]["iqc"].get("mc_bound")} for m in ms}
    agent = errors[ms[0]][pair]["agent"] if ms else None
    out = {"per_m": per_m, "iqc_pair": iqc_pair, "agent": agent, "pair": pair}
    with_mc = [m for m in ms if per_m[m]["monte_carlo"] is not None]
    if not with_mc:
        return {**out, "holds": None, "reason": "Monte Carlo did not run (error_gain.monte_carlo = false)",
                "text": "not checked: Monte Carlo did not run (error_gain.monte_carlo = false)"}
    lost = [m for m in with_mc if per_m[m]["falsification"] < per_m[m]["monte_carlo"] * (1 - RTOL)]
    budget = per_m[with_mc[0]]["budget"]
    listing = ", ".join(f"{sig4(per_m[m]['falsification'])} against {sig4(per_m[m]['monte_carlo'])} at m = {m}"
                        for m in with_mc)
    if not lost:
        return {**out, "holds": True, "text": f"holds ({pair} pair, {budget} simulations each): {agent} "
                                              f"against Monte Carlo: {listing}"}
    worst = max(per_m[m]["monte_carlo"] / per_m[m]["falsification"] for m in lost
                if per_m[m]["falsification"] > 0) if any(per_m[m]["falsification"] > 0 for m in lost) else None
    late = [m for m in lost if _best_index(errors[m][pair].get("agent_curve")) >= 0.75 * budget]
    reason = (f"Monte Carlo found the larger ratio at {_ms(lost)} in the same budget of {budget} simulations"
              + (f", by up to {sig4(100 * (worst - 1))} %" if worst is not None else ""))
    if late:
        reason += (f"; {agent}'s best came in the last quarter of its budget at {_ms(late)} (still improving: "
                   "the budget is too small for it)")
    return {**out, "holds": False, "lost": lost, "reason": reason,
            "text": f"does not hold ({pair} pair): {agent} against Monte Carlo: {listing}; {reason}"}


def _best_index(curve) -> int:
    """1-based simulation at which a best-so-far curve reached its final value (0 without a curve)."""
    if not curve:
        return 0
    return int(np.argmax(np.asarray(curve, float) >= curve[-1])) + 1


def _finding_iv(res: dict) -> dict:
    ms = sorted(res["error_gain"])
    gammas = {m: {"without": iqc_entry(res, m, "nominal")["gamma"], "with": iqc_entry(res, m, "error")["gamma"],
                  "status_without": iqc_entry(res, m, "nominal")["status"], "status_with": iqc_entry(res, m, "error")["status"],
                  "verified_without": iqc_entry(res, m, "nominal")["verified"],
                  "verified_with": iqc_entry(res, m, "error")["verified"]} for m in ms}
    both = [m for m in ms if gammas[m]["verified_with"] and gammas[m]["verified_without"]]
    out = {"gamma": gammas, "checked_m": both}
    unverified: dict[str, list[int]] = {}
    for m in ms:
        if m not in both:
            pair = gammas[m]["status_with"], gammas[m]["status_without"]
            unverified.setdefault(pair[0] if pair[0] == pair[1] else " / ".join(pair), []).append(m)
    statuses = "; ".join(f"{_ms(v)}: {k}" for k, v in unverified.items())
    if not both:
        return {**out, "holds": None, "reason": "no m has both gammas verified",
                "text": f"not checked: no m has both gammas verified (status with / without Delta_E: {statuses})"}
    listing = ", ".join(f"{sig4(gammas[m]['with'])} against {sig4(gammas[m]['without'])} at m = {m}" for m in both)
    rest = f"; without both gammas verified (status with / without Delta_E): {statuses}" if statuses else ""
    bad = [m for m in both if gammas[m]["with"] < gammas[m]["without"] * (1 - RTOL)]
    if not bad:
        return {**out, "holds": True, "text": f"holds: gamma with Delta_E against without: {listing}{rest}"}
    # only a raised gamma without Delta_E can put it above the one with: raising that one widens the gap
    loose = [m for m in bad if iqc_entry(res, m, "nominal").get("above_grid_solution")]
    tight = [m for m in bad if m not in loose]
    parts = []
    if loose:
        optima = ", ".join(f"{sig4(iqc_entry(res, m, 'error').get('gamma_grid'))} against "
                           f"{sig4(iqc_entry(res, m, 'nominal').get('gamma_grid'))} at m = {m}" for m in loose)
        parts.append(f"at {_ms(loose)} the gamma without Delta_E was verified only above its grid solution "
                     f"(Table III), so the two bounds are not equally tight; their grid solutions, with against "
                     f"without: {optima}")
    if tight:
        parts.append("adding Delta_E only enlarges the uncertainty set, so a smaller gamma with it is a "
                     f"solver accuracy problem at {_ms(tight)} (iqc.eps, iqc.grid)")
    reason = "; ".join(parts)
    return {**out, "holds": False, "reason": reason,
            "text": f"does not hold: gamma with Delta_E against without: {listing}; {reason}{rest}"}


def _finding_v(res: dict, gammas: dict) -> dict:
    s = res["sandwich"]
    gain = s["gain"]
    ms = sorted(gammas)
    upper = {m: gammas[m]["with"] for m in ms}
    ratios = {m: gain / upper[m] for m in ms if gammas[m]["verified_with"] and upper[m]}
    out = {"falsified_gain": gain, "gamma_with_error": upper, "ratio": ratios,
           "violations": [m for m, r in ratios.items() if r > 1 + RTOL]}
    if not ratios:
        return {**out, "holds": None, "reason": "no gamma with Delta_E was verified",
                "text": f"not checked: no gamma with Delta_E was verified (falsified lower bound {sig4(gain)})"}
    listing = "; ".join(f"m = {m}: {sig4(gain)} <= gain <= {sig4(upper[m])} (ratio {sig4(r)}, gap a factor "
                        f"{sig4(1 / r) if r > 0 else '-'})" for m, r in ratios.items())
    if not out["violations"]:
        return {**out, "holds": True,
                "text": f"holds: {listing}. The true gain lies between the two: the gap is what this run "
                        "cannot resolve (a search that has not found the worst disturbance, a conservative "
                        "IQC bound, or both)"}
    reason = (f"the falsified gain exceeds gamma at {_ms(out['violations'])}: the model with Delta_E does not "
              "cover the nonlinear loop there; the Delta_E bound it was given is itself a falsified lower bound "
              "and may be too small")
    return {**out, "holds": False, "reason": reason, "text": f"does not hold: {listing}; {reason}"}


def findings(res: dict) -> dict[str, dict]:
    """The paper's findings (i)-(v) checked on the results of a run.

    Each entry: ``holds`` (True, False or None when not checkable), ``text`` (the sentence of the
    report), ``reason`` where it does not hold or is not checked, and the numbers behind it.
    """
    out = {"i_training_loss_grows_as_m_shrinks": _finding_i(res),
           "ii_error_bound_shrinks_as_m_grows": _finding_ii(res),
           "iii_falsification_beats_monte_carlo": _finding_iii(res),
           "iv_gamma_with_error_at_least_without": _finding_iv(res)}
    out["v_sandwich_falsified_gain_below_gamma"] = _finding_v(res, out["iv_gamma_with_error_at_least_without"]["gamma"])
    return out


FINDING_NAMES = {"i_training_loss_grows_as_m_shrinks": "(i) T_L grows as m shrinks",
                 "ii_error_bound_shrinks_as_m_grows": "(ii) the Delta_E bound shrinks as m grows",
                 "iii_falsification_beats_monte_carlo": "(iii) falsification's bound >= Monte Carlo's at "
                                                        "equal budget",
                 "iv_gamma_with_error_at_least_without": "(iv) gamma with Delta_E >= gamma without",
                 "v_sandwich_falsified_gain_below_gamma": "(v) falsified lower bound of the nonlinear loop's "
                                                          "gain <= gamma with Delta_E"}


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
                "chain end to end in about a minute. Its numbers are too coarse to judge the paper's findings "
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
    L += ["## Table I: CFNN reduction (losses: the data term of eq. (13))", ""]
    if res["cfnn"]:
        L += ["| m | T_L | V_L | PCA T_L | PCA V_L | Delta size | PCA Delta size | epochs (best; ended by) | time s |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in sorted(res["cfnn"], key=lambda r: -r["m"]):
            L.append(f"| {r['m']} | {sig4(r['train_loss'])} | {sig4(r['val_loss'])} | {sig4(r['pca_train_loss'])} "
                     f"| {sig4(r['pca_val_loss'])} | {sig4(r['delta_size'])} | {sig4(r['pca_delta_size'])} "
                     f"| {r['epochs']} ({sig4(r.get('best_epoch'))}; {r.get('stopped', '-')}) | {_s(r['seconds'])} |")
    else:
        L.append(f"No reduction: the LPV model has l = {len(res['lpv']['params'])} parameter(s).")
    ch = res["choice"]
    analysed = sorted({int(k.split("-")[0]) for k in res["iqc"]})
    L += ["", f"Chosen m: {', '.join(map(str, ch['chosen']))} (the reduced sizes whose Delta is at most "
          f"{sig4(ch['rule']['max_ratio'])} times the full LFT's {ch['full_delta_size']}, with m = 0 and m = l); "
          f"each gets a Delta_E bound (Table II). Analysed by the IQC (iqc.ms): "
          f"{', '.join(map(str, analysed)) or 'none'}.{_not_chosen(config, ch['chosen'])}", ""]
    L += _table_ii(res) + _table_iii(res) + _sandwich(res, found) + _disturbance(res)
    L += ["## Stage times", "", "Seconds of the original computation, also when served from the cache.", "",
          "| stage | seconds | from the cache |", "|---|---|---|"]
    for name, st in res["stages"].items():
        limited = " (reached its time limit)" if st.get("time_limited") else ""
        seconds = "-" if st.get("seconds") is None else f"{st['seconds']:.2f}"
        L.append(f"| {name} | {seconds}{limited} | {'yes' if st['from_cache'] else 'no'} |")
    if plots:
        L += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(L) + "\n"


def _not_chosen(config: StudyConfig, chosen: list[int]) -> str:
    """The sentence for the m of ``iqc.ms`` that were not chosen (hence not analysed), if any."""
    missing = sorted(set(config.iqc.ms or ()) - set(chosen))
    return (f" iqc.ms also names {_ms(missing)}, not among the chosen m: not analysed." if missing else "")


def _table_ii(res: dict) -> list[str]:
    errors = res["error_gain"]
    L = ["## Table II: Delta_E bound, max ||delta y|| / ||d|| (eq. (14))", "",
         "Two error pairs per m: **eom**, where the nonlinear and the model loop differ only in the EOM "
         "(on the UAS they share the aerodynamics, propulsion, actuators, wind and sensors; the paper's "
         "Delta_E; finding (ii) is judged on it), and **iqc**, where the model loop is what the IQC analysis "
         "sees (its bound is the Delta_E the IQC uses). Bounds are over valid runs and prefixes only: a run "
         "that left H, whose parameters left the IQC's bounds, or that diverged is cut short there and "
         "counts only up to its last valid sample.", "",
         "| m | Delta size | pair | falsification | Monte Carlo | budget | runs cut short (falsification / MC) "
         "| time s (falsification / MC) |",
         "|---|---|---|---|---|---|---|---|"]
    agent = None
    for m in sorted(errors):
        for pair in pairs_of(errors):
            e = errors[m][pair]
            agent = e["agent"] + (" started from the worst case of the linear loop at trim (model seeding)"
                                  if e.get("model_seed") else "")
            same = f" (= {e['same_as']})" if e.get("same_as") else ""
            L.append(f"| {m} | {res['models'][m]['delta_size']} | {pair}{same} | {sig4(e['agent_bound'])} "
                     f"| {sig4(e.get('mc_bound'))} | {e['budget']} | {_invalid_text(e.get('agent_invalid'))} / "
                     f"{_invalid_text(e.get('mc_invalid'))} | {_s(e.get('agent_seconds'))} / "
                     f"{_s(e.get('mc_seconds'))} |")
    L += ["", f"Falsifier: {agent or '-'}; the IQC analysis uses the larger of the two bounds of the iqc pair."
          + (" A pair marked (= iqc) repeats the iqc pair: this system has no subsystems beside its EOM, so "
             "the two pairs are one."
             if any(e.get("same_as") for entry in errors.values() for e in entry.values()) else ""), ""]
    return L


def _table_iii(res: dict) -> list[str]:
    L = ["## Table III: IQC gamma with and without Delta_E", "",
         "| m | gamma with Delta_E | gamma without | status (with / without) | Delta_E bound used | LMI size "
         "(with / without) | time s (with / without) |",
         "|---|---|---|---|---|---|---|"]
    for m in sorted(res["error_gain"]):
        w, n = iqc_entry(res, m, "error"), iqc_entry(res, m, "nominal")
        L.append(f"| {m} | {sig4(w['gamma'])} | {sig4(n['gamma'])} | {w['status']} / {n['status']} "
                 f"| {sig4(w.get('beta'))} | {sig4(w['lmi_dim'])} / {sig4(n['lmi_dim'])} "
                 f"| {_s(w['seconds'])} / {_s(n['seconds'])} |")
    notes = [f"- {key}: {entry['message']}" for key, entry in sorted(res["iqc"].items())
             if entry.get("message") and not entry.get("verified")]
    raised = [f"- {key}: {entry['message']}" for key, entry in sorted(res["iqc"].items())
              if entry.get("above_grid_solution")]
    L += [""] + (["Analyses without a verified gamma:", ""] + notes + [""] if notes else [])
    L += ["Gammas verified only above their grid solution (looser than the analysis can give with "
          "more refinement rounds, iqc.max_rounds):", ""] + raised + [""] if raised else []
    return L


def _sandwich(res: dict, found: dict) -> list[str]:
    s = res["sandwich"]
    item = found["v_sandwich_falsified_gain_below_gamma"]
    horizon = f" over a horizon of {sig4(s['horizon_s'])} s" if s.get("horizon_s") is not None else ""
    invalid = s.get("invalid")
    excluded = ("" if invalid is None else " (none cut short)" if not invalid["total"] else
                f" ({_invalid_text(invalid)} of them cut short, counted up to their last valid sample)")
    z = _output(res)
    L = [f"## Sandwich: the nonlinear loop's gain from d to {z}", "",
         f"{s['agent']}{' (model-seeded)' if s.get('model_seed') else ''} searched d{horizon} in {s['n_simulations']} simulations{excluded} and found the "
         f"ratio ||{z}|| / ||d|| = {sig4(s['gain'])}: a lower bound of the nonlinear loop's gain. The IQC gamma "
         "with Delta_E is an upper bound, so the true gain lies between the two.", ""]
    if item["ratio"]:
        L += ["| m | lower bound (falsified) | gamma with Delta_E | ratio | upper / lower |", "|---|---|---|---|---|"]
        for m, r in item["ratio"].items():
            L.append(f"| {m} | {sig4(s['gain'])} | {sig4(item['gamma_with_error'][m])} | {sig4(r)} "
                     f"| {sig4(1 / r) if r > 0 else '-'} |")
        L += ["", "A ratio near 1 pins the gain down; a small ratio leaves a gap that this run cannot "
              "attribute: the search may not have found the worst disturbance, the IQC bound may be "
              "conservative, or both.", ""]
    else:
        L += ["No gamma with Delta_E was verified, so the gain has no upper bound in this run.", ""]
    return L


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
        L += ["", "H-inf norm of the linear loop from each group of channels of d to x_bar, in these units "
              "and in the physical units used before (sensor noise in the states' units, turbulence per "
              "unit variance of its held samples):", "",
              "| group | H-inf norm (normalised d) | before (physical units) |", "|---|---|---|"]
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
              f"{sig4(check['rate'])}, beside the kinematics: max |p| dt = {sig4(check['p_max_dt'])}, "
              f"max |{v}'| dt = {sig4(check['phi_dot_max_dt'])}.", ""]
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

