"""The paper's findings (i)-(v) checked on the numbers of one study run (the ``findings`` of the report),
and the choice (vi) the study exists to make.

(i) the CFNN's training loss T_L grows as m shrinks; (ii) the Delta_E bound shrinks as m grows
(judged on the ``eom`` pair where every m has it); (iii) falsification's bound is at least Monte
Carlo's at equal budget; (iv) gamma with Delta_E is at least gamma without (with each pair's
bound); (v) the falsified lower bound of the nonlinear loop's gain is at most gamma with the iqc
pair's Delta_E (the sandwich); (vi) which LFT the numbers recommend, in each Delta_E setting
(:func:`pipeline.study.trade_off.recommendation`). Each finding has
``holds`` (true / false, or null when this run has too few numbers to check it), ``text`` (the
sentence of report.md, with the reason where it does not hold) and the numbers behind it.
"""

from __future__ import annotations

import numpy as np

from pipeline.study.results import bound, iqc_entry, ms_text, settings_of, sig4
from pipeline.study.trade_off import WITHIN, recommendation

#: relative tolerance of the comparisons in the findings (solver accuracy)
RTOL = 1e-6


def _judged(errors: dict) -> str:
    """The pair findings (ii) and (iii) are judged on: "eom" where every m has it, else "iqc"."""
    return "eom" if errors and all("eom" in e for e in errors.values()) else "iqc"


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
    reason = (f"the training at {ms_text(cut)} ended at its epoch or time limit (cfnn.epochs, cfnn.max_seconds), "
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
    limited = [m for m in ms if errors[m][pair].get("agent_converged") is False]
    limited_text = (f"budget-limited: the searches at {ms_text(limited)} stopped on their budget before their "
                    "stopping rule held" if limited else "")
    if not bad:
        return {"holds": True, "bound": bounds, "pair": pair, "budget_limited": limited,
                "text": f"holds ({pair} pair; the larger of the two searches' bounds): {listing}"
                        + (f"; {limited_text}" if limited else "")}
    budget = errors[ms[0]][pair]["budget"]
    why = "; ".join(f"at m = {b} it is {sig4(bounds[b])}, above {sig4(bounds[a])} at m = {a}" for a, b in bad)
    invalid = {m: errors[m][pair].get("agent_invalid", {}).get("total", 0) for m in ms}
    reason = (f"each bound is the largest ratio found in {budget} simulations per search (a lower bound of "
              "the true gain of Delta_E), so a search that falls short at the smaller m, or a true gain that "
              "does not fall with m, gives this order")
    if limited:
        reason += f"; {limited_text}"
    if any(invalid.values()):
        reason += f"; of the {budget} runs of {errors[ms[0]][pair]['agent']}, these were cut short at the edge of H " \
                  "or of the scheduling bounds (counted only up to there): " + ", ".join(
                      f"{invalid[m]} at m = {m}" for m in ms if invalid[m])
    return {"holds": False, "bound": bounds, "pair": pair, "budget_limited": limited,
            "violations": [[a, b] for a, b in bad], "reason": reason,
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
    reason = (f"Monte Carlo found the larger ratio at {ms_text(lost)} in the same budget of {budget} simulations"
              + (f", by up to {sig4(100 * (worst - 1))} %" if worst is not None else ""))
    if late:
        reason += (f"; {agent}'s best came in the last quarter of its budget at {ms_text(late)} (still improving: "
                   "the budget is too small for it)")
    return {**out, "holds": False, "lost": lost, "reason": reason,
            "text": f"does not hold ({pair} pair): {agent} against Monte Carlo: {listing}; {reason}"}


def _best_index(curve) -> int:
    """1-based simulation at which a best-so-far curve reached its final value (0 without a curve)."""
    if not curve:
        return 0
    return int(np.argmax(np.asarray(curve, float) >= curve[-1])) + 1


#: why an m has no pair of verified gammas, by the status of its analyses (with, without Delta_E)
_STATUS_WHY = {"not analysed": "the IQC analysis did not run for them (iqc.ms)",
               "infeasible": "the IQC analysis found no certificate of robust stability, with Delta_E or without",
               "timeout": "the IQC analysis ran past its time limit (iqc.timeout_s)",
               "failed": "the IQC analysis failed (Table III says why)"}


def _why_unverified(pair: tuple[str, str]) -> str:
    """Why an m with analyses of status ``(with, without)`` Delta_E has no two verified gammas."""
    if pair[0] == pair[1] and pair[0] in _STATUS_WHY:
        return _STATUS_WHY[pair[0]]
    return f"the analysis with Delta_E ended {pair[0]!r}, the one without {pair[1]!r}"


def _finding_iv_in(res: dict, setting: str) -> dict:
    """Finding (iv) with the ``setting`` pair's Delta_E bound."""
    ms = sorted(res["error_gain"])
    gammas = {m: {"without": iqc_entry(res, m, "nominal")["gamma"], "with": iqc_entry(res, m, setting)["gamma"],
                  "status_without": iqc_entry(res, m, "nominal")["status"],
                  "status_with": iqc_entry(res, m, setting)["status"],
                  "verified_without": iqc_entry(res, m, "nominal")["verified"],
                  "verified_with": iqc_entry(res, m, setting)["verified"]} for m in ms}
    both = [m for m in ms if gammas[m]["verified_with"] and gammas[m]["verified_without"]]
    out = {"gamma": gammas, "checked_m": both}
    unverified: dict[str, list[int]] = {}
    for m in ms:
        if m not in both:
            why = _why_unverified((gammas[m]["status_with"], gammas[m]["status_without"]))
            unverified.setdefault(why, []).append(m)
    statuses = "; ".join(f"at {ms_text(v)}, {k}" for k, v in unverified.items())
    if not both:
        return {**out, "holds": None, "reason": "no m has both gammas verified",
                "text": f"not checked: no m has a verified gamma both with and without Delta_E ({statuses})"}
    listing = ", ".join(f"{sig4(gammas[m]['with'])} against {sig4(gammas[m]['without'])} at m = {m}" for m in both)
    rest = f". Not checked where there is no pair of verified gammas: {statuses}" if statuses else ""
    bad = [m for m in both if gammas[m]["with"] < gammas[m]["without"] * (1 - RTOL)]
    if not bad:
        return {**out, "holds": True, "text": f"holds: gamma with Delta_E against without: {listing}{rest}"}
    # only a raised gamma without Delta_E can put it above the one with: raising that one widens the gap
    loose = [m for m in bad if iqc_entry(res, m, "nominal").get("above_grid_solution")]
    tight = [m for m in bad if m not in loose]
    parts = []
    if loose:
        optima = ", ".join(f"{sig4(iqc_entry(res, m, setting).get('gamma_grid'))} against "
                           f"{sig4(iqc_entry(res, m, 'nominal').get('gamma_grid'))} at m = {m}" for m in loose)
        parts.append(f"at {ms_text(loose)} the gamma without Delta_E was verified only above its grid solution "
                     f"(Table III), so the two bounds are not equally tight; their grid solutions, with against "
                     f"without: {optima}")
    if tight:
        parts.append("adding Delta_E only enlarges the uncertainty set, so a smaller gamma with it is a "
                     f"solver accuracy problem at {ms_text(tight)} (iqc.eps, iqc.grid)")
    reason = "; ".join(parts)
    return {**out, "holds": False, "reason": reason,
            "text": f"does not hold: gamma with Delta_E against without: {listing}; {reason}{rest}"}


def _finding_iv(res: dict) -> dict:
    """Finding (iv) in each Delta_E setting of the run (the iqc pair's first: the sound one)."""
    settings = sorted(settings_of(res), key=lambda s: s != "iqc")
    if not settings:
        return {"holds": None, "gamma": {}, "per_setting": {}, "reason": "no analysis with Delta_E ran",
                "text": "not checked: no analysis with Delta_E ran (iqc.delta_e)"}
    per = {s: _finding_iv_in(res, s) for s in settings}
    verdicts = [p["holds"] for p in per.values()]
    holds = False if False in verdicts else True if True in verdicts else None
    text = "; ".join(f"with the {s} pair's bound, {p['text']}" for s, p in per.items())
    out = {"holds": holds, "per_setting": per, "gamma": per[settings[0]]["gamma"], "setting": settings[0],
           "text": text}
    reasons = [f"{s}: {p['reason']}" for s, p in per.items() if p.get("reason")]
    return {**out, "reason": "; ".join(reasons)} if reasons else out


def _finding_v(res: dict) -> dict:
    """The sandwich against gamma with the iqc pair's bound (the one sound for the nonlinear loop)."""
    ms = sorted(res["error_gain"])
    gain = res["sandwich"]["gain"]
    upper = {m: iqc_entry(res, m, "iqc")["gamma"] for m in ms}
    ratios = {m: gain / upper[m] for m in ms if iqc_entry(res, m, "iqc")["verified"] and upper[m]}
    out = {"falsified_gain": gain, "gamma_with_error": upper, "ratio": ratios,
           "violations": [m for m, r in ratios.items() if r > 1 + RTOL]}
    if not ratios:
        return {**out, "holds": None, "reason": "no gamma with the iqc pair's Delta_E was verified",
                "text": f"not checked: no gamma with the iqc pair's Delta_E was verified (falsified lower bound "
                        f"{sig4(gain)})"}
    listing = "; ".join(f"m = {m}: {sig4(gain)} <= gain <= {sig4(upper[m])} (ratio {sig4(r)}, gap a factor "
                        f"{sig4(1 / r) if r > 0 else '-'})" for m, r in ratios.items())
    if not out["violations"]:
        return {**out, "holds": True,
                "text": f"holds: {listing}. The true gain lies between the two: the gap is what this run "
                        "cannot resolve (a search that has not found the worst disturbance, a conservative "
                        "IQC bound, or both)"}
    reason = (f"the falsified gain exceeds gamma at {ms_text(out['violations'])}: the model with Delta_E does not "
              "cover the nonlinear loop there; the Delta_E bound it was given is itself a falsified lower bound "
              "and may be too small")
    return {**out, "holds": False, "reason": reason, "text": f"does not hold: {listing}; {reason}"}


def findings(res: dict) -> dict[str, dict]:
    """The paper's findings (i)-(v) checked on the results of a run, and the choice (vi) made from them.

    Each entry: ``holds`` (True, False or None when not checkable), ``text`` (the sentence of the
    report), ``reason`` where it does not hold or is not checked, and the numbers behind it.
    """
    out = {"i_training_loss_grows_as_m_shrinks": _finding_i(res),
           "ii_error_bound_shrinks_as_m_grows": _finding_ii(res),
           "iii_falsification_beats_monte_carlo": _finding_iii(res),
           "iv_gamma_with_error_at_least_without": _finding_iv(res)}
    out["v_sandwich_falsified_gain_below_gamma"] = _finding_v(res)
    out["vi_recommended_lft"] = recommendation(res)
    return out


FINDING_NAMES = {"i_training_loss_grows_as_m_shrinks": "(i) T_L grows as m shrinks",
                 "ii_error_bound_shrinks_as_m_grows": "(ii) the Delta_E bound shrinks as m grows",
                 "iii_falsification_beats_monte_carlo": "(iii) falsification's bound >= Monte Carlo's at "
                                                        "equal budget",
                 "iv_gamma_with_error_at_least_without": "(iv) gamma with Delta_E >= gamma without",
                 "v_sandwich_falsified_gain_below_gamma": "(v) falsified lower bound of the nonlinear loop's "
                                                          "gain <= gamma with the iqc pair's Delta_E",
                 "vi_recommended_lft": f"(vi) the LFT to use: the smallest Delta whose gamma with Delta_E is within "
                                       f"{WITHIN:.0%} of the least"}
