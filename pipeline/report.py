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
from pipeline.config import StudyConfig, load_config

#: relative tolerance of the comparisons in the findings (solver accuracy)
RTOL = 1e-6

#: the error pairs, in the order of Table II
PAIRS = ("eom", "iqc")
PAIR_TEXT = {"eom": "EOM only (the paper's Delta_E)", "iqc": "what the IQC sees"}
#: the performance output the gains are measured on
OUTPUT = "the performance output (x_bar on the UAS, y on a small system)"


def _output(res: dict) -> str:
    """The name of the performance output of this run's system."""
    return "x_bar" if res["system"] == "uas" else "y"

_NOT_ANALYSED = {"gamma": None, "verified": False, "status": "not analysed", "lmi_dim": None, "seconds": None}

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


def _pairs(errors: dict) -> list[str]:
    """The error pairs this run has, in the order of :data:`PAIRS`."""
    return [p for p in PAIRS if errors and all(p in e for e in errors.values())]


def _bound(e: dict) -> float:
    """The larger of the agent's and Monte Carlo's bound of one error pair."""
    values = [v for v in (e.get("agent_bound"), e.get("mc_bound")) if v is not None]
    return max(values)


def _beta(entry: dict) -> float:
    """The Delta_E bound the IQC analysis uses: the ``iqc`` pair's larger bound (agent, Monte Carlo).

    Parameters
    ----------
    entry : dict
        ``res["error_gain"][m]``: ``{"iqc": E, "eom": E}``.
    """
    return _bound(entry["iqc"])


def _iqc(res: dict, m: int, label: str) -> dict:
    return res["iqc"].get(f"{m}-{label}", _NOT_ANALYSED)


def _g(v: Any) -> str:
    """A number to four significant digits ("-" for a missing one)."""
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return format(float(v), ".4g")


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
    listing = ", ".join(f"{_g(r['train_loss'])} at m = {r['m']}" for r in rows)
    if len(rows) < 2:
        return {"holds": None, "T_L": t_l,
                "reason": f"{len(rows)} reduced size(s) trained (the LPV model has l = "
                          f"{len(res['lpv']['params'])}); two are needed",
                "text": f"not checked: {len(rows)} reduced size(s) trained (l = {len(res['lpv']['params'])})"
                        + (f"; T_L = {listing}" if rows else "")}
    bad = [(a, b) for a, b in zip(rows, rows[1:]) if a["train_loss"] < b["train_loss"] * (1 - RTOL)]
    if not bad:
        return {"holds": True, "T_L": t_l, "text": f"holds: T_L = {listing}"}
    why = "; ".join(f"T_L at m = {a['m']} ({_g(a['train_loss'])}) is below T_L at m = {b['m']} "
                    f"({_g(b['train_loss'])})" for a, b in bad)
    cut = [r["m"] for r in rows if r.get("stopped") in ("epochs", "time")]
    reason = (f"the training at {_ms(cut)} ended at its epoch or time limit (cfnn.epochs, cfnn.max_seconds), "
              "not by early stopping, so its loss is not the converged one"
              if cut else "each training is one local optimum of eq. (13), from one seed")
    return {"holds": False, "T_L": t_l, "reason": reason, "text": f"does not hold: {why}; {reason}"}


def _finding_ii(res: dict) -> dict:
    errors = res["error_gain"]
    ms = sorted(errors)
    pair = _judged(errors)
    bounds = {m: _bound(errors[m][pair]) for m in ms}
    listing = ", ".join(f"{_g(bounds[m])} at m = {m}" for m in ms)
    if len(ms) < 2:
        return {"holds": None, "bound": bounds, "reason": "fewer than two m", "text": "not checked: fewer than two m"}
    bad = [(a, b) for a, b in zip(ms, ms[1:]) if bounds[a] < bounds[b] * (1 - RTOL)]
    if not bad:
        return {"holds": True, "bound": bounds, "pair": pair,
                "text": f"holds ({pair} pair; the larger of the two searches' bounds): {listing}"}
    budget = errors[ms[0]][pair]["budget"]
    why = "; ".join(f"at m = {b} it is {_g(bounds[b])}, above {_g(bounds[a])} at m = {a}" for a, b in bad)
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
    listing = ", ".join(f"{_g(per_m[m]['falsification'])} against {_g(per_m[m]['monte_carlo'])} at m = {m}"
                        for m in with_mc)
    if not lost:
        return {**out, "holds": True, "text": f"holds ({pair} pair, {budget} simulations each): {agent} "
                                              f"against Monte Carlo: {listing}"}
    worst = max(per_m[m]["monte_carlo"] / per_m[m]["falsification"] for m in lost
                if per_m[m]["falsification"] > 0) if any(per_m[m]["falsification"] > 0 for m in lost) else None
    late = [m for m in lost if _best_index(errors[m][pair].get("agent_curve")) >= 0.75 * budget]
    reason = (f"Monte Carlo found the larger ratio at {_ms(lost)} in the same budget of {budget} simulations"
              + (f", by up to {_g(100 * (worst - 1))} %" if worst is not None else ""))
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
    gammas = {m: {"without": _iqc(res, m, "nominal")["gamma"], "with": _iqc(res, m, "error")["gamma"],
                  "status_without": _iqc(res, m, "nominal")["status"], "status_with": _iqc(res, m, "error")["status"],
                  "verified_without": _iqc(res, m, "nominal")["verified"],
                  "verified_with": _iqc(res, m, "error")["verified"]} for m in ms}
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
    listing = ", ".join(f"{_g(gammas[m]['with'])} against {_g(gammas[m]['without'])} at m = {m}" for m in both)
    rest = f"; without both gammas verified (status with / without Delta_E): {statuses}" if statuses else ""
    bad = [m for m in both if gammas[m]["with"] < gammas[m]["without"] * (1 - RTOL)]
    if not bad:
        return {**out, "holds": True, "text": f"holds: gamma with Delta_E against without: {listing}{rest}"}
    # only a raised gamma without Delta_E can put it above the one with: raising that one widens the gap
    loose = [m for m in bad if _iqc(res, m, "nominal").get("above_grid_solution")]
    tight = [m for m in bad if m not in loose]
    parts = []
    if loose:
        optima = ", ".join(f"{_g(_iqc(res, m, 'error').get('gamma_grid'))} against "
                           f"{_g(_iqc(res, m, 'nominal').get('gamma_grid'))} at m = {m}" for m in loose)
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
                "text": f"not checked: no gamma with Delta_E was verified (falsified lower bound {_g(gain)})"}
    listing = "; ".join(f"m = {m}: {_g(gain)} <= gain <= {_g(upper[m])} (ratio {_g(r)}, gap a factor "
                        f"{_g(1 / r) if r > 0 else '-'})" for m, r in ratios.items())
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
          f"Sample time {_g(res['dt'])} s. The LPV model has l = {len(res['lpv']['params'])} scheduling "
          f"parameter{'' if len(res['lpv']['params']) == 1 else 's'} rho = {', '.join(res['lpv']['params'])} "
          f"(priority order {', '.join(res['lpv']['order'])}); "
          f"the full LFT's Delta has size {res['lft']['delta_size']} (blocks "
          f"{', '.join(f'{k}: {v}' for k, v in res['lft']['block_sizes'].items())}).", "",
          f"Coverage data: {cov['method']}, {cov['n_runs']} runs in the database, {cov['rejected']} rejected "
          f"(V_i < L_v), {len(cov['selected'])} selected with {cov['n_samples']} samples "
          f"(MD discrepancy {_g(disc)} over {', '.join(cov.get('selection_variables', []))}).", ""]
    L += _coverage_lines(cov, res.get("models", {}))
    L += ["## Table I: CFNN reduction (losses: the data term of eq. (13))", ""]
    if res["cfnn"]:
        L += ["| m | T_L | V_L | PCA T_L | PCA V_L | Delta size | PCA Delta size | epochs (best; ended by) | time s |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in sorted(res["cfnn"], key=lambda r: -r["m"]):
            L.append(f"| {r['m']} | {_g(r['train_loss'])} | {_g(r['val_loss'])} | {_g(r['pca_train_loss'])} "
                     f"| {_g(r['pca_val_loss'])} | {_g(r['delta_size'])} | {_g(r['pca_delta_size'])} "
                     f"| {r['epochs']} ({_g(r.get('best_epoch'))}; {r.get('stopped', '-')}) | {_s(r['seconds'])} |")
    else:
        L.append(f"No reduction: the LPV model has l = {len(res['lpv']['params'])} parameter(s).")
    ch = res["choice"]
    analysed = sorted({int(k.split("-")[0]) for k in res["iqc"]})
    L += ["", f"Chosen m: {', '.join(map(str, ch['chosen']))} (the reduced sizes whose Delta is at most "
          f"{_g(ch['rule']['max_ratio'])} times the full LFT's {ch['full_delta_size']}, with m = 0 and m = l); "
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
        for pair in _pairs(errors):
            e = errors[m][pair]
            agent = e["agent"] + (" started from the worst case of the linear loop at trim (model seeding)"
                                  if e.get("model_seed") else "")
            same = f" (= {e['same_as']})" if e.get("same_as") else ""
            L.append(f"| {m} | {res['models'][m]['delta_size']} | {pair}{same} | {_g(e['agent_bound'])} "
                     f"| {_g(e.get('mc_bound'))} | {e['budget']} | {_invalid_text(e.get('agent_invalid'))} / "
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
        w, n = _iqc(res, m, "error"), _iqc(res, m, "nominal")
        L.append(f"| {m} | {_g(w['gamma'])} | {_g(n['gamma'])} | {w['status']} / {n['status']} "
                 f"| {_g(w.get('beta'))} | {_g(w['lmi_dim'])} / {_g(n['lmi_dim'])} "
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
    horizon = f" over a horizon of {_g(s['horizon_s'])} s" if s.get("horizon_s") is not None else ""
    invalid = s.get("invalid")
    excluded = ("" if invalid is None else " (none cut short)" if not invalid["total"] else
                f" ({_invalid_text(invalid)} of them cut short, counted up to their last valid sample)")
    z = _output(res)
    L = [f"## Sandwich: the nonlinear loop's gain from d to {z}", "",
         f"{s['agent']}{' (model-seeded)' if s.get('model_seed') else ''} searched d{horizon} in {s['n_simulations']} simulations{excluded} and found the "
         f"ratio ||{z}|| / ||d|| = {_g(s['gain'])}: a lower bound of the nonlinear loop's gain. The IQC gamma "
         "with Delta_E is an upper bound, so the true gain lies between the two.", ""]
    if item["ratio"]:
        L += ["| m | lower bound (falsified) | gamma with Delta_E | ratio | upper / lower |", "|---|---|---|---|---|"]
        for m, r in item["ratio"].items():
            L.append(f"| {m} | {_g(s['gain'])} | {_g(item['gamma_with_error'][m])} | {_g(r)} "
                     f"| {_g(1 / r) if r > 0 else '-'} |")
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
        L.append(f"| {name} | {unit} | {_g(scale)} |")
    if dist.get("hinf_by_group"):
        before = dist.get("hinf_by_group_physical", {})
        L += ["", "H-inf norm of the linear loop from each group of channels of d to x_bar, in these units "
              "and in the physical units used before (sensor noise in the states' units, turbulence per "
              "unit variance of its held samples):", "",
              "| group | H-inf norm (normalised d) | before (physical units) |", "|---|---|---|"]
        L += [f"| {g} | {_g(v)} | {_g(before[g]) if g in before else '-'} |" for g, v in dist["hinf_by_group"].items()]
    return L + [""]


def _coverage_lines(cov: dict, models: dict) -> list[str]:
    """How much of H the selected data span, the rate check, and the SLTV bounds given to the IQC."""
    L = []
    if cov.get("range_fraction"):
        L += ["Share of each selection variable's envelope range spanned by the selected samples: "
              + ", ".join(f"{v} {_g(f)}" for v, f in cov["range_fraction"].items()) + ".", ""]
    for v, check in (cov.get("rate_check") or {}).items():
        L += [f"Largest increment of {v} per sample over consecutive samples of the selected runs: "
              f"{_g(check['rate'])}, beside the kinematics: max |p| dt = {_g(check['p_max_dt'])}, "
              f"max |{v}'| dt = {_g(check['phi_dot_max_dt'])}.", ""]
    rows = [(m, name, b) for m, entry in sorted(models.items(), key=lambda kv: int(kv[0]))
            for name, b in entry.get("bounds", {}).items()]
    if rows:
        L += ["SLTV descriptions given to the IQC (range and largest increment per sample, from "
              "consecutive samples of the selected runs):", "",
              "| m | parameter | lower | upper | rate |", "|---|---|---|---|---|"]
        L += [f"| {m} | {name} | {_g(b['range'][0])} | {_g(b['range'][1])} | {_g(b['rate'])} |" for m, name, b in rows]
        L += [""]
    return L


# ---------------------------------------------------------------------------------------- plots
def _integer_m(ax, ms) -> None:
    ax.set_xticks(list(ms))
    ax.set_xlabel("m (0: linearised, l: full LPV)")


def _log_if_wide(ax, values, axis: str = "y", span: float = 20.0) -> None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x) and x > 0], float)
    if v.size and v.max() / v.min() > span:
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")


def _plots(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []

    def save(fig, name: str, *, dpi: int = 110) -> None:
        fig.savefig(out / name, dpi=dpi, bbox_inches="tight")
        plt.close(fig)
        made.append(name)

    if res["cfnn"]:
        fig = _plot_cfnn(plt, res)
        save(fig, "cfnn_loss.png")
    if res["error_gain"]:
        save(_plot_falsification(plt, res), "falsification.png")
        save(_plot_error_bounds(plt, res), "delta_e.png")
        save(_plot_gamma(plt, res), "gamma.png")
    unit = np.asarray(res["coverage"]["unit_samples"])
    if unit.size:
        save(_plot_coverage(plt, res, unit), "coverage.png", dpi=90)
    return made


def _plot_cfnn(plt, res: dict):
    rows = sorted(res["cfnn"], key=lambda r: r["m"])
    m = [r["m"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for key, label, style, colour in (("train_loss", "CFNN T_L", "o-", "C0"), ("val_loss", "CFNN V_L", "s-", "C1"),
                                      ("pca_train_loss", "PCA T_L", "o--", "C0"),
                                      ("pca_val_loss", "PCA V_L", "s--", "C1")):
        ax.semilogy(m, [r[key] for r in rows], style, color=colour, mfc="none" if "pca" in key else colour,
                    label=label)
    ax.set_xticks(m)
    ax.set(xlabel="m (reduced parameters)", ylabel="loss (data term of eq. 13)",
           title=f"CFNN and PCA loss against m (l = {len(res['lpv']['params'])})")
    if len(m) == 1:
        ax.set_xlim(m[0] - 1, m[0] + 1)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _plot_falsification(plt, res: dict):
    errors = res["error_gain"]
    s = res["sandwich"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, pair in zip(axes, PAIRS):
        if pair not in _pairs(errors):
            ax.set_axis_off()
            continue
        for i, (m, entry) in enumerate(sorted(errors.items())):
            e = entry[pair]
            ax.plot(np.arange(1, len(e["agent_curve"]) + 1), e["agent_curve"], "-", color=f"C{i}",
                    label=f"m = {m}, {e['agent']}")
            if e.get("mc_curve"):
                ax.plot(np.arange(1, len(e["mc_curve"]) + 1), e["mc_curve"], "--", color=f"C{i}",
                        label=f"m = {m}, Monte Carlo")
        ax.set(xlabel="simulations", ylabel="best ||delta y|| / ||d|| so far",
               title=f"Delta_E, {pair} pair ({PAIR_TEXT[pair]})")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[2]
    ax.plot(np.arange(1, len(s["curve"]) + 1), s["curve"], "-k", label=s["agent"])
    ax.set(xlabel="simulations", ylabel="best ||output|| / ||d|| so far",
           title="nonlinear loop's gain (sandwich: lower bound)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _plot_error_bounds(plt, res: dict):
    errors = res["error_gain"]
    ms = sorted(errors)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    values = []
    for pair, colour in zip(PAIRS, ("C0", "C1")):
        if pair not in _pairs(errors):
            continue
        for key, style, who in (("agent_bound", "o-", "falsification"), ("mc_bound", "s--", "Monte Carlo")):
            ys = [errors[m][pair].get(key) for m in ms]
            if all(y is None for y in ys):
                continue
            values += ys
            ax.plot(ms, [np.nan if y is None else y for y in ys], style, color=colour, mfc="none" if key ==
                    "mc_bound" else colour, label=f"{pair} pair, {who}")
    _integer_m(ax, ms)
    if len(ms) == 1:
        ax.set_xlim(ms[0] - 1, ms[0] + 1)
    _log_if_wide(ax, values)
    ax.set(ylabel="Delta_E bound (max ||delta y|| / ||d||)", title="Delta_E bound against m (Table II)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _plot_gamma(plt, res: dict):
    """Bars per chosen m: gamma with and without Delta_E; a line: the sandwich's lower bound."""
    ms = sorted(res["error_gain"])
    gain = res["sandwich"]["gain"]
    series = [("gamma with Delta_E", [_iqc(res, m, "error") for m in ms], "C3"),
              ("gamma without Delta_E", [_iqc(res, m, "nominal") for m in ms], "C0")]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(ms) + 4), 4))
    width = 0.38
    x = np.arange(len(ms))
    heights = [gain]
    for j, (label, entries, colour) in enumerate(series):
        ys = np.array([e["gamma"] if e["verified"] and e["gamma"] is not None else np.nan for e in entries])
        heights += list(ys[np.isfinite(ys)])
        pos = x + (j - 0.5) * width
        ax.bar(pos, np.nan_to_num(ys), width, color=colour, label=label)
        for p, y, e in zip(pos, ys, entries):
            if np.isfinite(y):
                ax.annotate(_g(y), (p, y), xytext=(0, 2), textcoords="offset points", ha="center",
                            va="bottom", fontsize=7)
            else:           # no bar: its status at the bottom of the axes (also on a log axis)
                ax.annotate(e["status"], (p, 0.02), xycoords=("data", "axes fraction"), ha="center",
                            va="bottom", fontsize=7, rotation=90, color=colour,
                            bbox={"fc": "white", "ec": "none", "pad": 1})
    ax.axhline(gain, color="k", ls="--", lw=1.2, label=f"falsified lower bound {_g(gain)} (sandwich)")
    ax.set_xticks(x, [str(m) for m in ms])
    ax.set_xlim(-0.7, len(ms) - 0.3)
    ax.set_xlabel("m (0: linearised, l: full LPV)")
    positive = [h for h in heights if h > 0]
    if positive and max(positive) / min(positive) > 20:
        ax.set_yscale("log")
        ax.set_ylim(min(positive) / 3, max(positive) * 3)
    else:
        ax.set_ylim(0, 1.15 * max(heights))
    ax.set(ylabel="l2 gain from d to the performance output",
           title="IQC gamma (upper bound) and the falsified lower bound")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def _plot_coverage(plt, res: dict, unit: np.ndarray):
    from matplotlib.colors import LogNorm
    names = res["coverage"]["variables"]
    # The scheduling parameters first (the coverage that matters for the LPV model).
    first = [names.index(p) for p in res["lpv"]["params"] if p in names]
    cols = first + [i for i in range(len(names)) if i not in first]
    unit, names = unit[:, cols], [names[i] for i in cols]
    k = min(unit.shape[1], 6)
    bins = 15
    counts = {(i, j): np.histogram2d(unit[:, j], unit[:, i], bins=bins, range=[[0, 1], [0, 1]])[0]
              for i in range(k) for j in range(k) if i != j}
    norm = LogNorm(1, max(2.0, max((c.max() for c in counts.values()), default=2.0)))
    fig, axes = plt.subplots(k, k, figsize=(1.9 * k + 1.5, 1.9 * k), squeeze=False)
    fig.subplots_adjust(top=0.93, wspace=0.2, hspace=0.12)
    image = None
    for i in range(k):
        for j in range(k):
            ax = axes[i][j]
            if i == j:
                ax.hist(unit[:, i], bins=20, range=(0, 1), color="C0")
                ax.set_yticks([])
            else:
                empty = np.ma.masked_equal(counts[(i, j)].T, 0)     # empty cells white
                image = ax.imshow(empty, origin="lower", extent=(0, 1, 0, 1), aspect="auto",
                                  cmap="viridis", norm=norm)
                ax.set_yticks([0, 0.5, 1], ["0", "0.5", "1"])
            ax.set_xticks([0, 0.5, 1], ["0", "0.5", "1"])
            ax.tick_params(labelsize=7)
            if i < k - 1:
                ax.set_xticklabels([])
            else:
                ax.set_xlabel(names[j], fontsize=8)
            if j > 0 or i == j:
                ax.set_yticklabels([])
            if j == 0:
                ax.set_ylabel(names[i] if i else f"{names[i]}\n(histogram)", fontsize=8)
    if image is not None:
        fig.colorbar(image, ax=axes, label="samples per cell (log scale; white: none)", shrink=0.8)
    fig.suptitle(f"Selected coverage samples ({unit.shape[0]}) in the envelope H, each variable scaled to "
                 "[0, 1] (0: lower bound, 1: upper bound); diagonal: histograms", fontsize=9, y=0.97)
    return fig


# ---------------------------------------------------------------------------------------- files
def write_report(res: dict, config: StudyConfig, out: str | Path, *, quick: bool | None = None,
                 config_file: str | Path | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``report.json`` and (with ``config.report.plots``) the PNG plots.

    Parameters
    ----------
    res : dict
        The results of :meth:`pipeline.study.Study.run`.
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
    plots = _plots(res, out) if config.report.plots else []
    coverage = {k: v for k, v in res["coverage"].items() if k != "unit_samples"}
    payload = {**{k: v for k, v in res.items() if k != "coverage"}, "coverage": coverage,
               "configuration": run, "settings": asdict(config), "findings": found, "plots": plots}
    paths = {"json": out / "report.json", "md": out / "report.md"}
    paths["json"].write_text(json.dumps(jsonable(payload, infinity="inf"), indent=1))
    paths["md"].write_text(_markdown(res, found, plots, run, config))
    return paths

