"""The study's report: ``report.md``, ``report.json`` (every number) and PNG plots.

Analogues of the paper's tables: I (CFNN losses per m with PCA beside, Delta sizes, times),
II (the Delta_E bound per m: falsification against Monte Carlo at the same budget), III (IQC gamma
with and without Delta_E per m), and the findings of the paper checked on this run's numbers,
under ``findings`` in the JSON, each with ``holds`` (true / false, or null when this run has too
few numbers to check it, with the reason) and the numbers behind it. Every number comes from the
run's stages (computed or loaded from the cache); nothing is filled in.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from agents.base import jsonable
from pipeline.config import StudyConfig

#: relative tolerance of the comparisons in the findings (solver accuracy)
RTOL = 1e-6


def _beta(entry: dict) -> float:
    return max(entry["agent_bound"], entry.get("mc_bound") or 0.0)


_NOT_ANALYSED = {"gamma": None, "verified": False, "status": "not analysed", "lmi_dim": None, "seconds": None}


def _iqc(res: dict, m: int, label: str) -> dict:
    return res["iqc"].get(f"{m}-{label}", _NOT_ANALYSED)


def findings(res: dict) -> dict[str, dict]:
    """The paper's findings (i)-(v) checked on the results of a run."""
    out: dict[str, dict] = {}
    rows = sorted(res["cfnn"], key=lambda r: r["m"])
    t_l = {r["m"]: r["train_loss"] for r in rows}
    if len(rows) >= 2:
        holds = all(a["train_loss"] >= b["train_loss"] * (1 - RTOL) for a, b in zip(rows, rows[1:]))
        out["i_training_loss_grows_as_m_shrinks"] = {"holds": holds, "T_L": t_l}
    else:
        out["i_training_loss_grows_as_m_shrinks"] = {
            "holds": None, "T_L": t_l,
            "reason": f"{len(rows)} reduced size(s) trained (the LPV system has l = {len(res['lpv']['params'])})"}

    errors = res["error_gain"]
    ms = sorted(errors)
    betas = {m: _beta(errors[m]) for m in ms}
    out["ii_error_bound_shrinks_as_m_grows"] = {
        "holds": all(betas[a] >= betas[b] * (1 - RTOL) for a, b in zip(ms, ms[1:])) if len(ms) >= 2 else None,
        "bound": betas}

    compare = {m: {"falsification": errors[m]["agent_bound"], "monte_carlo": errors[m].get("mc_bound"),
                   "budget": errors[m]["budget"]} for m in ms}
    with_mc = [m for m in ms if errors[m].get("mc_bound") is not None]
    out["iii_falsification_beats_monte_carlo"] = {
        "holds": all(errors[m]["agent_bound"] >= errors[m]["mc_bound"] * (1 - RTOL) for m in with_mc)
        if with_mc else None, "per_m": compare, "agent": res["error_gain"][ms[0]]["agent"] if ms else None}

    gammas = {m: {"without": _iqc(res, m, "nominal")["gamma"], "with": _iqc(res, m, "error")["gamma"],
                  "status_without": _iqc(res, m, "nominal")["status"], "status_with": _iqc(res, m, "error")["status"],
                  "verified_without": _iqc(res, m, "nominal")["verified"],
                  "verified_with": _iqc(res, m, "error")["verified"]} for m in ms}
    both = [m for m in ms if gammas[m]["verified_with"] and gammas[m]["verified_without"]]
    out["iv_gamma_with_error_at_least_without"] = {
        "holds": all(gammas[m]["with"] >= gammas[m]["without"] * (1 - RTOL) for m in both) if both else None,
        "gamma": gammas, "checked_m": both}

    gain = res["sandwich"]["gain"]
    ratios = {m: gain / gammas[m]["with"] for m in ms if gammas[m]["verified_with"] and gammas[m]["with"]}
    out["v_sandwich_falsified_gain_below_gamma"] = {
        "holds": all(r <= 1 + RTOL for r in ratios.values()) if ratios else None,
        "falsified_gain": gain, "gamma_with_error": {m: gammas[m]["with"] for m in ms},
        "ratio": ratios, "violations": [m for m, r in ratios.items() if r > 1 + RTOL]}
    for item in out.values():
        if item["holds"] is None and "reason" not in item:
            item["reason"] = "too few verified numbers in this run to check it"
    return out


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def _markdown(res: dict, found: dict, plots: list[str]) -> str:
    L = [f"# Case study report: {res['system']}", "",
         f"Sample time {res['dt']} s. LPV parameters rho = {res['lpv']['params']} (priority order "
         f"{res['lpv']['order']}), full LFT Delta size {res['lft']['delta_size']} "
         f"(blocks {res['lft']['block_sizes']}). Coverage: {res['coverage']['method']}, "
         f"{res['coverage']['n_runs']} runs in the database, {res['coverage']['rejected']} rejected "
         f"(V_i < L_v), {len(res['coverage']['selected'])} selected ({res['coverage']['n_samples']} samples, "
         f"MD discrepancy {_fmt(res['coverage']['discrepancy'][-1] if res['coverage']['discrepancy'] else None)}).",
         "", "## Table I: CFNN reduction (loss = data term of eq. (13))", ""]
    if res["cfnn"]:
        L += ["| m | T_L | V_L | PCA T_L | PCA V_L | Delta | PCA Delta | epochs | time s |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in sorted(res["cfnn"], key=lambda r: -r["m"]):
            L.append(f"| {r['m']} | {_fmt(r['train_loss'])} | {_fmt(r['val_loss'])} | {_fmt(r['pca_train_loss'])} "
                     f"| {_fmt(r['pca_val_loss'])} | {r['delta_size']} | {r['pca_delta_size']} | {r['epochs']} "
                     f"| {_fmt(r['seconds'], '.1f')} |")
    else:
        L.append(f"No reduction: the LPV system has l = {len(res['lpv']['params'])} parameter(s).")
    L += ["", f"Chosen m (Delta size at most {res['choice']['rule']['max_ratio']} x the full LFT's, plus "
          f"0 and l): {res['choice']['chosen']}", "",
          "## Table II: Delta_E bound, max ||dy|| / ||d|| (eq. (14))", "",
          "| m | Delta size | falsification | Monte Carlo | budget | time s (agent / MC) |", "|---|---|---|---|---|---|"]
    for m, e in sorted(res["error_gain"].items()):
        L.append(f"| {m} | {res['models'][m]['delta_size']} | {_fmt(e['agent_bound'])} | {_fmt(e.get('mc_bound'))} "
                 f"| {e['budget']} | {_fmt(e['agent_seconds'], '.1f')} / {_fmt(e.get('mc_seconds'), '.1f')} |")
    L += ["", f"Falsifier: {next(iter(res['error_gain'].values()))['agent'] if res['error_gain'] else '-'}; "
          "the IQC analysis uses the larger of the two bounds.", "",
          "## Table III: IQC gamma with Delta_E (without)", "",
          "| m | gamma with Delta_E | gamma without | status (with / without) | LMI dim | time s |",
          "|---|---|---|---|---|---|"]
    for m in sorted(res["error_gain"]):
        w, n = _iqc(res, m, "error"), _iqc(res, m, "nominal")
        L.append(f"| {m} | {_fmt(w['gamma'])} | {_fmt(n['gamma'])} | {w['status']} / {n['status']} "
                 f"| {w['lmi_dim']} / {n['lmi_dim']} | {_fmt(w['seconds'], '.1f')} / {_fmt(n['seconds'], '.1f')} |")
    s = res["sandwich"]
    L += ["", f"Nonlinear system's own gain ||y|| / ||d|| found by {s['agent']} in {s['n_simulations']} "
          f"simulations: {_fmt(s['gain'])}.", "", "## Findings", ""]
    names = {"i_training_loss_grows_as_m_shrinks": "(i) T_L grows as m shrinks",
             "ii_error_bound_shrinks_as_m_grows": "(ii) the Delta_E bound shrinks as m grows",
             "iii_falsification_beats_monte_carlo": "(iii) falsification's bound >= Monte Carlo's at equal budget",
             "iv_gamma_with_error_at_least_without": "(iv) gamma with Delta_E >= gamma without",
             "v_sandwich_falsified_gain_below_gamma": "(v) falsified nonlinear gain <= IQC gamma with Delta_E"}
    for key, item in found.items():
        verdict = {True: "holds", False: "does NOT hold", None: "not checked"}[item["holds"]]
        detail = {k: v for k, v in item.items() if k != "holds"}
        L.append(f"- {names[key]}: **{verdict}**. `{json.dumps(jsonable(detail, infinity='inf'))}`")
    L += ["", "## Stage times (s; original computation, also when served from the cache)", "",
          "| stage | seconds | from cache |", "|---|---|---|"]
    for name, st in res["stages"].items():
        L.append(f"| {name} | {st['seconds']:.2f} | {st['from_cache']} |")
    if plots:
        L += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(L) + "\n"


def _plots(res: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    made = []

    def save(fig, name: str, *, dpi: int = 100, tight: bool = True) -> None:
        if tight:
            fig.tight_layout()
        fig.savefig(out / name, dpi=dpi)
        plt.close(fig)
        made.append(name)

    if res["cfnn"]:
        rows = sorted(res["cfnn"], key=lambda r: r["m"])
        m = [r["m"] for r in rows]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for key, label in (("train_loss", "CFNN T_L"), ("val_loss", "CFNN V_L"), ("pca_val_loss", "PCA V_L")):
            ax.semilogy(m, [r[key] for r in rows], "o-", label=label)
        ax.set(xlabel="m", ylabel="loss (eq. 13)", title="CFNN loss against m")
        ax.legend()
        save(fig, "cfnn_loss.png")
    if res["error_gain"]:
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, (m, e) in enumerate(sorted(res["error_gain"].items())):
            ax.plot(np.arange(1, len(e["agent_curve"]) + 1), e["agent_curve"], "-", color=f"C{i}",
                    label=f"m={m} {e['agent']}")
            if e.get("mc_curve"):
                ax.plot(np.arange(1, len(e["mc_curve"]) + 1), e["mc_curve"], "--", color=f"C{i}",
                        label=f"m={m} Monte Carlo")
        ax.set(xlabel="simulations", ylabel="best ||dy|| / ||d||", title="Falsification of Delta_E")
        ax.legend(fontsize=7)
        save(fig, "falsification.png")
    unit = np.asarray(res["coverage"]["unit_samples"])
    names = res["coverage"]["variables"]
    if unit.size:
        # The scheduling parameters first (the coverage that matters for the LPV model).
        first = [names.index(p) for p in res["lpv"]["params"] if p in names]
        cols = first + [i for i in range(len(names)) if i not in first]
        unit, names = unit[:, cols], [names[i] for i in cols]
        k = min(unit.shape[1], 6)
        fig, axes = plt.subplots(k, k, figsize=(1.8 * k, 1.8 * k), squeeze=False)
        for i in range(k):
            for j in range(k):
                ax = axes[i][j]
                if i == j:
                    ax.hist(unit[:, i], bins=20, range=(0, 1))
                else:
                    ax.hist2d(unit[:, j], unit[:, i], bins=15, range=[[0, 1], [0, 1]])
                ax.set_xticks([])
                ax.set_yticks([])
                if i == k - 1:
                    ax.set_xlabel(names[j], fontsize=7)
                if j == 0:
                    ax.set_ylabel(names[i], fontsize=7)
        fig.suptitle("Selected coverage samples (normalised envelope)", fontsize=9)
        save(fig, "coverage.png", dpi=90, tight=False)
    ms = sorted(res["error_gain"])
    if ms:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for label, key in (("with Delta_E", "error"), ("without", "nominal")):
            g = [_iqc(res, m, key)["gamma"] for m in ms]
            ax.plot(ms, [np.nan if v is None else v for v in g], "o-", label=f"gamma {label}")
        ax.axhline(res["sandwich"]["gain"], color="k", ls=":", label="falsified nonlinear gain")
        ax.set(xlabel="m", ylabel="gamma", title="IQC gamma against m")
        ax.legend(fontsize=8)
        save(fig, "gamma.png")
    return made


def write_report(res: dict, config: StudyConfig, out: str | Path) -> dict[str, Path]:
    """Write ``report.md``, ``report.json`` and the plots into ``out``; return their paths."""
    out = Path(out)
    found = findings(res)
    plots = _plots(res, out) if config.report.plots else []
    coverage = {k: v for k, v in res["coverage"].items() if k != "unit_samples"}
    payload = {**{k: v for k, v in res.items() if k != "coverage"}, "coverage": coverage,
               "settings": asdict(config), "findings": found, "plots": plots}
    paths = {"json": out / "report.json", "md": out / "report.md"}
    paths["json"].write_text(json.dumps(jsonable(payload, infinity="inf"), indent=1))
    paths["md"].write_text(_markdown(res, found, plots))
    return paths
