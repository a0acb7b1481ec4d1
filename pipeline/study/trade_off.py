"""The trade-off the study exists to make: Table III (gamma without and with each Delta_E bound, each
beside its frozen lower bound), the choice of LFT from it (finding (vi)) and gamma against the size
of the certified box.

Every verified gamma is an upper bound of the loop's robust l2 gain; the frozen bound (the worst
gain of the loop frozen at a parameter point of the SLTV box, Delta_E at 0) is a lower bound of
every gamma that any multipliers could certify over that box. So a ratio gamma / lower bound near 1
says the analysis is tight, a large one that the multipliers (or the parameters' variation) cost
the rest; and an analysis that did not verify still has a floor, which decides some choices
without it (:func:`recommendation`).
"""

from __future__ import annotations

import math

from pipeline.study.results import iqc_entry, ms_text, settings_of, sig4

#: finding (vi): the smallest Delta whose gamma with Delta_E is within this fraction of the least
WITHIN = 0.10
#: relative tolerance of "below the lower bound" (solver accuracy)
RTOL = 1e-6
SETTING_TEXT = {"nominal": "none", "eom": "eom pair's (EOM only, the paper's)",
                "iqc": "iqc pair's (the whole nonlinear loop)"}


def bound_text(entry: dict) -> str:
    """``3.235 <= 3.236``: the frozen lower bound beside the gamma (or its status)."""
    lower = entry.get("lower_bound")
    low = ("-" if lower is None else "inf (unstable frozen point)" if math.isinf(lower) else sig4(lower))
    upper = sig4(entry["gamma"]) if entry.get("verified") else f"({entry['status']})"
    return f"{low} <= {upper}"


def table_iii(res: dict) -> list[str]:
    """Table III: per m, gamma without Delta_E and with each setting's bound, beside the lower bound."""
    labels = ["nominal", *settings_of(res)]
    L = ["## Table III: IQC gamma without and with Delta_E, each beside its frozen lower bound", "",
         "Two Delta_E settings: the **eom** pair's bound (the modelling error of the EOM alone, the paper's "
         "setting) and the **iqc** pair's (the loop the IQC sees against the nonlinear loop: sound for the "
         "whole nonlinear loop). The lower bound is the worst gain of the loop frozen at a point of the SLTV box "
         "(Delta_E at 0; centre, corners, a grid, then a local search from the worst point): no multiplier can "
         "certify less, with Delta_E or without, so every verified gamma must lie above it and the ratio says how "
         "tight the analysis is.", "",
         "| m | Delta size | Delta_E | Delta_E bound | frozen lower bound <= gamma | ratio | status | LMI size "
         "| time s |", "|---|---|---|---|---|---|---|---|---|"]
    for m in sorted(res["error_gain"]):
        for label in labels:
            e = iqc_entry(res, m, label)
            seconds = "-" if e.get("seconds") is None else f"{float(e['seconds']):.1f}"
            L.append(f"| {m} | {res['models'][m]['delta_size']} | {SETTING_TEXT[label]} | {sig4(e.get('beta'))} "
                     f"| {bound_text(e)} | {sig4(e.get('ratio'))} | {e['status']} | {sig4(e['lmi_dim'])} "
                     f"| {seconds} |")
    L += [""] + _multiplier_lines(res, labels) + _stage_line(res) + _lower_bound_lines(res) + _notes(res)
    return L


def _multiplier_lines(res: dict, labels: list[str]) -> list[str]:
    """Which multipliers certified each m's gammas (per-block, or with the coupled full-block one)."""
    used: dict[str, list[int]] = {}
    for m in sorted(res["error_gain"]):
        names = {iqc_entry(res, m, label).get("multiplier") for label in labels} - {None}
        for name in sorted(names):
            used.setdefault(name, []).append(m)
    if not used:
        return []
    return ["Multipliers: " + "; ".join(f"{ms_text(ms)}: {name}" for name, ms in used.items())
            + " (iqc.coupled adds the full-block multiplier over all SLTV blocks of a model with more than one).", ""]


def _stage_line(res: dict) -> list[str]:
    """The IQC stage's wall time in this run (its jobs: the analyses and the frozen bounds)."""
    stage = res.get("iqc_stage")
    if not stage:
        return []
    return [f"The IQC stage: {stage['jobs']} jobs (analyses and frozen bounds, with iqc.box_scales those of the "
            f"scaled boxes), {stage['computed']} computed in this run and the others read from the cache or implied, "
            f"{stage['workers']} at a time: {stage['seconds']:.1f} s of wall time.", ""]


def _lower_bound_lines(res: dict) -> list[str]:
    """Where each m's lower bound was found, and any verified gamma below it (which would be a fault)."""
    rows = []
    for m in sorted(res["error_gain"]):
        e = iqc_entry(res, m, "nominal")
        if e.get("lower_bound") is None:
            if e.get("lower_bound_status"):
                rows.append(f"m = {m}: no lower bound ({e['lower_bound_status']})")
            continue
        point = ", ".join(f"{k} = {sig4(v)}" for k, v in (e.get("lower_bound_point") or {}).items())
        rows.append(f"m = {m}: {sig4(e['lower_bound'])}, found at the {e.get('lower_bound_found_by')}"
                    + (f" ({point})" if point else "") + f" in {sig4(e.get('lower_bound_seconds'))} s")
    L = ["Frozen lower bounds: " + "; ".join(rows) + ".", ""] if rows else []
    below = [f"{m}-{label}" for m in sorted(res["error_gain"]) for label in ["nominal", *settings_of(res)]
             if (iqc_entry(res, m, label).get("ratio") or 1.0) < 1 - RTOL]
    if below:
        L += [f"Inconsistent: the verified gamma of {', '.join(below)} lies below its frozen lower bound, which "
              "no certificate can; the analysis or the bound is wrong there.", ""]
    return L


def _notes(res: dict) -> list[str]:
    notes = [f"- {key}: {entry['message']}" for key, entry in sorted(res["iqc"].items())
             if entry.get("message") and not entry.get("verified")]
    raised = [f"- {key}: {entry['message']}" for key, entry in sorted(res["iqc"].items())
              if entry.get("above_grid_solution")]
    L = (["Analyses without a verified gamma:", ""] + notes + [""] if notes else [])
    if raised:
        L += ["Gammas verified only above their grid solution (looser than the analysis can give with more "
              "refinement rounds, iqc.max_rounds):", ""] + raised + [""]
    return L


def _recommend(res: dict, setting: str) -> dict:
    """Finding (vi) in one Delta_E setting (see :func:`recommendation`)."""
    ms = sorted(res["error_gain"])
    size = {m: res["models"][m]["delta_size"] for m in ms}
    entries = {m: iqc_entry(res, m, setting) for m in ms}
    verified = {m: float(e["gamma"]) for m, e in entries.items() if e.get("verified") and e["gamma"] is not None}
    absent = [m for m in ms if entries[m]["status"] == "not analysed"]
    open_ = [m for m in ms if m not in verified and m not in absent]
    head = f"with the {setting} pair's bound"
    if not verified:
        why = "; ".join(f"m = {m} {entries[m]['status']}" for m in open_) or "no m was analysed"
        return {"decided": False, "recommended": None,
                "text": f"{head}, no gamma was verified ({why}), so the numbers recommend no LFT"}
    least_m = min(verified, key=verified.get)
    least = verified[least_m]
    within = [m for m in verified if verified[m] <= (1 + WITHIN) * least]
    pick = min(within, key=lambda m: (size[m], verified[m]))
    # an m without a verified gamma could still change the choice unless its lower bound (a floor of
    # any gamma it could get) rules that out: by being a smaller Delta within 10 % of the least, or by
    # lowering the least so far that the pick falls out of the 10 %
    undecided, ruled_out = [], []
    for m in open_:
        lower = entries[m].get("lower_bound")
        floor = 0.0 if lower is None else lower
        could_join = size[m] < size[pick] and floor <= (1 + WITHIN) * least
        could_displace = floor * (1 + WITHIN) < verified[pick]
        (undecided if could_join or could_displace else ruled_out).append((m, lower))
    chosen = (f"m = {pick} (Delta size {size[pick]}): its gamma {sig4(verified[pick])} is within "
              f"{WITHIN:.0%} of the least, {sig4(least)} at m = {least_m}"
              + (f"; verified within it also {ms_text(m for m in within if m != pick)}, with larger Deltas"
                 if len(within) > 1 else ""))
    out = {"recommended": pick, "least": least, "least_m": least_m, "within": sorted(within),
           "undecided": [m for m, _ in undecided], "gamma": verified}
    parts = [f"m = {m} ({entries[m]['status']}; frozen lower bound "
             f"{'unknown' if low is None else sig4(low)})" for m, low in undecided]
    ruled = [f"m = {m} ({entries[m]['status']}, but its frozen lower bound {sig4(low)} rules it out)"
             for m, low in ruled_out]
    if absent:
        ruled.append(f"{ms_text(absent)} not analysed (iqc.ms), so not among the candidates")
    if undecided:
        return {**out, "decided": False,
                "text": f"{head}, the verified gammas point to {chosen}; not decided, since "
                        + ", ".join(parts) + " could still be verified at a gamma that changes the choice"
                        + (f"; {', '.join(ruled)}" if ruled else "")}
    return {**out, "decided": True,
            "text": f"{head}: {chosen}" + (f"; {', '.join(ruled)}" if ruled else "")}


def recommendation(res: dict) -> dict:
    """Finding (vi): which LFT the numbers recommend, in each Delta_E setting.

    The smallest Delta whose verified gamma with Delta_E is within :data:`WITHIN` of the least
    verified one. An m whose analysis did not verify leaves the choice open unless its frozen
    lower bound (a floor of every gamma it could be certified with) rules it out: it must not be
    able to come within 10 % of the least with a smaller Delta, nor to lower the least so far
    that the choice falls out of the 10 %.
    """
    per = {s: _recommend(res, s) for s in settings_of(res)}
    if not per:
        return {"holds": None, "per_setting": {}, "reason": "no analysis with Delta_E ran (iqc.delta_e)",
                "text": "not decided: no analysis with Delta_E ran (iqc.delta_e)"}
    text = "; ".join(p["text"] for p in per.values())
    return {"holds": None, "decided": {s: p["decided"] for s, p in per.items()},
            "recommended": {s: p["recommended"] for s, p in per.items()}, "per_setting": per,
            "reason": "a choice made from the numbers, not a claim of the paper", "text": text}


def box_curve(res: dict) -> list[str]:
    """gamma without Delta_E and its lower bound against the scale of the SLTV box (``iqc.box_scales``)."""
    curve = res.get("box_curve") or {}
    if not curve:
        return []
    scales = sorted({e["box_scale"] for rows in curve.values() for e in rows})
    L = ["## gamma against the size of the certified box", "",
         "The analysis without Delta_E with every SLTV range scaled about its centre (1: the data's ranges of "
         "Table III). A smaller box certifies a smaller set of flights: the error envs end a run whose model "
         "scheduling leaves the box they are given (the same box), so fewer runs are admissible. The Delta_E "
         "bounds of Table II were falsified over the data's box.", "",
         "| m | " + " | ".join(f"scale {sig4(s)}" for s in scales) + " |", "|---|" + "---|" * len(scales)]
    for m, rows in sorted(curve.items(), key=lambda kv: int(kv[0])):
        by = {e["box_scale"]: e for e in rows}
        L.append(f"| {m} | " + " | ".join(bound_text(by[s]) if s in by else "-" for s in scales) + " |")
    return L + ["", "Each cell: frozen lower bound <= gamma (or the analysis' status).", ""]
