"""The report for a reader (pipeline.study.report) on results of the study's shape, made up here.

The fixture has the shape of ``Study.run``'s results: two error pairs per m (``eom``, ``iqc``)
with counts of invalid runs, the sandwich, IQC entries without Delta_E and with each pair's bound
(verified, not analysed and timed out), each with its frozen lower bound.
"""

from __future__ import annotations

import copy
import json

import matplotlib
import numpy as np
import pytest

from pipeline.study.config import load_config
from pipeline.study.findings import findings
from pipeline.study.plots import plot_box_curve, plot_coverage, plot_falsification, plot_gamma
from pipeline.study.report import configuration, write_report
from pipeline.study.results import bound, with_lower_bound
from pipeline.study.trade_off import recommendation

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

NO_INVALID = {"total": 0, "left_envelope": 0, "scheduling": 0, "diverged": 0}


def _pair(bound: float, mc: float, invalid: dict | None = None) -> dict:
    curve = list(np.linspace(0.5, 1.0, 8) * bound)
    return {"agent": "cmaes", "budget": 8, "agent_bound": bound, "agent_curve": curve, "agent_seconds": 1.25,
            "agent_simulations": 8, "agent_invalid": invalid or dict(NO_INVALID), "agent_converged": True,
            "agent_stop": "converged", "mc_bound": mc,
            "mc_curve": list(np.linspace(0.4, 1.0, 8) * mc), "mc_seconds": 0.5, "mc_simulations": 8,
            "mc_invalid": dict(NO_INVALID)}


def _iqc(gamma: float | None, status: str = "verified", beta: float | None = None, lower: float | None = None,
         setting: str | None = None, scale: float = 1.0) -> dict:
    entry = {"gamma": gamma, "verified": status == "verified", "status": status,
             "message": "" if status == "verified" else f"no result ({status})", "lmi_dim": 18, "seconds": 0.7}
    frozen = ({"status": "computed", "gamma": lower, "point": {"p": 0.5, "q": -0.25}, "found_by": "corner",
               "stable": True, "seconds": 1.5} if lower is not None else {"status": "failed", "gamma": None})
    return with_lower_bound(entry, frozen, delta_e=setting if beta is not None else None, beta=beta, box_scale=scale)


def results(ms=(0, 1, 2, 6)) -> dict:
    """Results of a made-up UAS run: l = 6, the bounds of the eom pair falling with m."""
    eom = {0: 0.123456789, 1: 0.0601, 2: 0.0402, 6: 0.0101}
    iqc_bound = {0: 0.2, 1: 0.25, 2: 0.3, 6: 0.05}
    rng = np.random.default_rng(0)
    res = {
        "system": "uas", "dt": 0.02,
        "lpv": {"params": ["p", "q", "r", "phi", "theta", "psi"], "order": ["u", "v", "w", "p"], "terms": 13,
                "degree": 2},
        "lft": {"block_sizes": {"p": 3, "q": 3, "r": 4, "phi": 10, "theta": 11, "psi": 4}, "delta_size": 35},
        "coverage": {"method": "cmaes on Coverage-v0", "n_runs": 16, "n_simulations": 40, "rejected": 2,
                     "selected": [0, 3, 5], "n_samples": 200, "discrepancy": [0.3, 0.21, 0.1234567],
                     "occupied_cells": 20, "spreads": [1.0] * 16, "curve": None,
                     "unit_samples": rng.uniform(size=(200, 8)),
                     "variables": ["Va", "alpha", "p", "q", "r", "phi", "theta", "psi"],
                     "selection_variables": ["p", "q", "r", "phi", "theta", "psi"]},
        "cfnn": [{"m": m, "train_loss": 1e-3 / m, "val_loss": 1.2e-3 / m, "pca_train_loss": 2e-3 / m,
                  "pca_val_loss": 2.2e-3 / m, "delta_size": 16 * m, "pca_delta_size": 18 * m, "epochs": 3,
                  "best_epoch": 3, "stopped": "epochs", "seconds": 2.0, "history": []} for m in (2, 1)],
        "choice": {"full_delta_size": 35, "chosen": list(ms),
                   "rule": {"max_ratio": 1.0, "include_full": True, "include_linear": True, "extra": []}},
        "error_gain": {m: {"eom": _pair(eom[m], 0.9 * eom[m],
                                        {"total": 3, "left_envelope": 2, "scheduling": 1, "diverged": 0}),
                           "iqc": _pair(iqc_bound[m], 1.1 * iqc_bound[m])} for m in ms},
        "sandwich": {"gain": 0.9071, "curve": [0.5, 0.8, 0.9071], "seconds": 1.0, "agent": "cmaes",
                     "n_simulations": 3, "invalid": {"total": 1, "left_envelope": 1, "scheduling": 0, "diverged": 0},
                     "horizon_s": 120.0},
        "iqc": {"0-nominal": _iqc(89.41, lower=89.0), "0-eom": _iqc(89.45, beta=0.1235, lower=89.0, setting="eom"),
                "0-iqc": _iqc(89.49, beta=0.22, lower=89.0, setting="iqc"), "6-nominal": _iqc(771.4, lower=80.0),
                "6-eom": _iqc(None, "timeout", beta=0.0101, lower=80.0, setting="eom"),
                "6-iqc": _iqc(None, "timeout", beta=0.055, lower=80.0, setting="iqc")},
        "models": {m: {"delta_size": {0: 0, 1: 16, 2: 33, 6: 35}[m], "block_sizes": {}, "bounds": {}} for m in ms},
        "disturbance": {"channels": ["wind_n", "gust_u"], "units": ["m/s", "unit Dryden intensity"],
                        "scale": [1.0, 1.5], "hinf_by_group": {"wind": 12.5, "gust": 3.25}},
        "stages": {"linearize": {"seconds": 0.01, "from_cache": False},
                   "cfnn-m1": {"seconds": 10.0, "from_cache": True, "time_limited": True}},
    }
    return {k: v for k, v in res.items() if k != "iqc"} | {"iqc": {k: v for k, v in res["iqc"].items()
                                                                     if int(k.split("-")[0]) in ms}}


def test_beta_is_the_larger_bound_of_a_pair():
    entry = results()["error_gain"][1]
    assert bound(entry["iqc"]) == pytest.approx(0.275)         # Monte Carlo's 1.1 x 0.25
    assert bound(entry["eom"]) == pytest.approx(0.0601)        # the agent's, above Monte Carlo's 0.9 x
    entry["iqc"].pop("mc_bound")
    assert bound(entry["iqc"]) == 0.25


def test_findings_judge_ii_on_the_eom_pair_and_state_the_sandwich():
    res = results()
    found = findings(res)
    # eom bounds fall with m (the iqc bounds do not): (ii) holds
    assert found["ii_error_bound_shrinks_as_m_grows"]["holds"] is True
    # CMA-ES beats Monte Carlo (0.9 x) on the eom pair at every m
    assert found["iii_falsification_beats_monte_carlo"]["holds"] is True
    item = found["v_sandwich_falsified_gain_below_gamma"]
    assert item["holds"] is True and item["ratio"] == {0: pytest.approx(0.9071 / 89.49)}
    assert "0.9071 <= gain <= 89.49" in item["text"] and "ratio 0.01014" in item["text"]
    swapped = copy.deepcopy(res)
    for m in swapped["error_gain"]:
        swapped["error_gain"][m]["eom"], swapped["error_gain"][m]["iqc"] = (swapped["error_gain"][m]["iqc"],
                                                                           swapped["error_gain"][m]["eom"])
    ii = findings(swapped)["ii_error_bound_shrinks_as_m_grows"]
    assert ii["holds"] is False and ii["violations"] == [[0, 1], [1, 2]]
    assert "at m = 1 it is 0.275, above 0.22 at m = 0" in ii["text"] and "simulations" in ii["reason"]


def test_finding_ii_and_table_ii_name_the_searches_that_stopped_on_their_budget(tmp_path):
    res = results()
    for m in (1, 6):
        res["error_gain"][m]["eom"].update(agent_converged=False, agent_stop="budget")
    ii = findings(res)["ii_error_bound_shrinks_as_m_grows"]
    assert ii["holds"] is True and ii["budget_limited"] == [1, 6]
    assert "budget-limited: the searches at m = 1, 6 stopped on their budget" in ii["text"]
    del res["error_gain"][2]["eom"]["agent_converged"]           # a result stored before searches recorded it
    text = write_report(res, load_config(quick=True), tmp_path, quick=True)["md"].read_text()
    assert "| 1 | 16 | eom | 0.0601 |" in text and "| 8 | budget, 8 |" in text and "| 8 | - |" in text
    assert findings(results())["ii_error_bound_shrinks_as_m_grows"]["budget_limited"] == []


def test_finding_i_names_the_trainings_cut_by_their_limit():
    res = results()
    res["cfnn"][0]["train_loss"] = 1e-2                       # m = 2 above m = 1
    i = findings(res)["i_training_loss_grows_as_m_shrinks"]
    assert i["holds"] is False
    assert "T_L at m = 1 (0.001) is below T_L at m = 2 (0.01)" in i["text"]
    assert "at m = 1, 2 ended at its epoch or time limit" in i["reason"]


def test_finding_iii_gives_the_reason_when_monte_carlo_wins():
    res = results()
    res["error_gain"][2]["eom"]["mc_bound"] = 2 * res["error_gain"][2]["eom"]["agent_bound"]
    iii = findings(res)["iii_falsification_beats_monte_carlo"]
    assert iii["holds"] is False and iii["lost"] == [2]
    assert "Monte Carlo found the larger ratio at m = 2 in the same budget of 8 simulations, by up to 100 %" \
        in iii["text"]


def test_report_md_is_for_a_reader(tmp_path):
    res = results()
    config = load_config(quick=True, overrides={"iqc": {"ms": [0, 4, 6]}})
    paths = write_report(res, config, tmp_path, quick=True, config_file="my.toml")
    text = paths["md"].read_text()
    assert "None" not in text and "{" not in text and "}" not in text
    assert "**Quick configuration**" in text and "`my.toml`" in text and "changed from the quick preset: iqc.ms" in text
    assert "iqc.ms also names m = 4, which are not among the chosen models: not analysed." in text
    assert ("the IQC analysis (Table III) ran for m = 0, 6, not for m = 1, 2 (the setting iqc.ms limits it)"
            in text)
    for symbol in ("T_L, V_L", "V_i, L_v", "MD discrepancy", "Delta_E", "gamma", "rho, l", "mu, m", "H"):
        assert f"- **{symbol}**:" in text
    assert "0.1235" in text and "0.123456" not in text            # four significant digits
    # Table II: both pairs with the invalid runs; Table III: each gamma beside its lower bound, a dash and the
    # status where there is none, never None
    assert ("| 0 | 0 | eom | 0.1235 | 0.1111 | 8 | converged, 8 | 3 (2 left H, 1 rho/mu out of the IQC bounds) / 0 |"
            in text)
    assert "| 0 | 0 | iqc | 0.2 | 0.22 | 8 | converged, 8 | 0 / 0 |" in text
    assert "| 0 | 0 | none | - | 89 <= 89.41 | 1.005 | verified | 18 | 0.7 |" in text
    assert "| 0 | 0 | iqc pair's (the whole nonlinear loop) | 0.22 | 89 <= 89.49 | 1.006 | verified |" in text
    assert "| 6 | 35 | eom pair's (EOM only, the paper's) | 0.0101 | 80 <= (timeout) | - | timeout |" in text
    assert "| 1 | 16 | none | - | - <= (not analysed) | - | not analysed | - | - |" in text
    assert "m = 6: 80, found at the corner (p = 0.5, q = -0.25) in 1.5 s" in text
    assert "Inconsistent" not in text and "gamma against the size" not in text
    assert "| wind_n | m/s | 1 |" in text and "| gust | 3.25 |" in text
    assert "over a horizon of 120 s in 3 simulations (1 (1 left H) of them cut short" in text
    assert "||x_bar|| / ||d|| = 0.9071" in text
    report = json.loads(paths["json"].read_text())
    assert report["error_gain"]["0"]["eom"]["agent_bound"] == 0.123456789      # full data kept
    expected = {"delta_e": "iqc", "beta": 0.055, "lower_bound": 80.0, "lower_bound_point": {"p": 0.5, "q": -0.25},
                "ratio": None}
    assert {k: report["iqc"]["6-iqc"][k] for k in expected} == expected
    assert report["iqc"]["0-nominal"]["delta_e"] is None and report["iqc"]["0-nominal"]["ratio"] == 89.41 / 89.0
    assert report["configuration"] == {"name": "quick", "changed": ["iqc.ms"], "file": "my.toml"}
    for name in ("gamma.png", "delta_e.png", "falsification.png", "coverage.png", "cfnn_loss.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_configuration_is_inferred_and_lists_the_changed_settings():
    config = load_config(quick=True, overrides={"error_gain": {"budget": 64}})
    assert configuration(config) == {"name": "quick", "changed": ["error_gain.budget"], "file": None}
    assert configuration(load_config())["name"] == "full"


@pytest.mark.parametrize("ms, gain, scale", [((0,), 50.0, "linear"), ((0,), 0.9071, "log"),
                                            ((0, 1, 2, 6), 0.9071, "log")])
def test_gamma_plot_with_one_and_many_m(ms, gain, scale):
    res = results(ms)
    res["sandwich"]["gain"] = gain
    fig = plot_gamma(plt, res)
    ax = fig.axes[0]
    # one tick per m, labelled with the integer m; a log axis once the values span decades
    assert [t.get_text() for t in ax.get_xticklabels()] == [str(m) for m in ms]
    assert ax.get_yscale() == scale
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"falsified lower bound {gain:.4g} (sandwich)" in labels
    plt.close(fig)


def test_coverage_plot_has_ticks_and_a_colour_bar():
    res = results()
    fig = plot_coverage(plt, res, np.asarray(res["coverage"]["unit_samples"]))
    grid, bar = fig.axes[:36], fig.axes[36:]
    assert len(bar) == 1 and "samples per cell" in bar[0].get_ylabel()
    assert list(grid[-1].get_xticks()) == [0, 0.5, 1] and grid[-1].get_xlabel() == "psi"
    assert grid[0].get_ylabel().startswith("p")          # the scheduling parameters first
    plt.close(fig)


def test_table_iii_names_the_gammas_verified_above_their_grid_optimum(tmp_path):
    res = results()
    res["iqc"]["0-iqc"] |= {"above_grid_solution": True,
                            "message": "verified with gamma^2 raised 0.98% above the last round's grid solution"}
    config = load_config(quick=True)
    text = write_report(res, config, tmp_path, quick=True)["md"].read_text()
    assert "Gammas verified only above their grid solution" in text
    assert "- 0-iqc: verified with gamma^2 raised 0.98% above the last round's grid solution" in text
    plain = write_report(results(), config, tmp_path / "plain", quick=True)["md"].read_text()
    assert "Gammas verified only above" not in plain


def test_table_iii_says_which_multipliers_certified_each_m(tmp_path):
    res = results()
    for key, entry in res["iqc"].items():
        entry["multiplier"] = "per-block + coupled:p,q" if key.startswith("6-") else "per-block"
    text = write_report(res, load_config(quick=True), tmp_path, quick=True)["md"].read_text()
    assert "Multipliers: m = 0: per-block; m = 6: per-block + coupled:p,q (iqc.coupled" in text
    assert "Multipliers:" not in write_report(results(), load_config(quick=True), tmp_path / "plain",
                                              quick=True)["md"].read_text()


def test_finding_iv_blames_a_loose_verification_not_the_solver():
    res = results()
    res["iqc"]["0-nominal"] |= {"above_grid_solution": True, "gamma_grid": 88.5}
    res["iqc"]["0-iqc"] |= {"gamma": 89.0, "gamma_grid": 88.9}
    iv = findings(res)["iv_gamma_with_error_at_least_without"]
    assert iv["holds"] is False and iv["per_setting"]["eom"]["holds"] is True
    assert "verified only above its grid solution" in iv["reason"] and "88.9 against 88.5 at m = 0" in iv["reason"]
    assert "solver accuracy" not in iv["reason"]
    res["iqc"]["0-nominal"]["above_grid_solution"] = False
    res["iqc"]["0-iqc"]["above_grid_solution"] = True     # a raised gamma with Delta_E explains nothing
    assert "solver accuracy problem at m = 0" in findings(res)["iv_gamma_with_error_at_least_without"]["reason"]
    res["iqc"]["0-iqc"]["above_grid_solution"] = False
    assert "solver accuracy problem at m = 0" in findings(res)["iv_gamma_with_error_at_least_without"]["reason"]


def test_report_sentences_say_why_and_compare_the_cfnn_with_its_pca_start(tmp_path):
    res = results()
    res["cfnn"][0] |= {"val_loss": res["cfnn"][0]["pca_val_loss"], "affine_pca_val_loss": 1e-4}   # m = 2
    res["cfnn"][1] |= {"affine_pca_val_loss": 5e-3}                                                # m = 1
    res["disturbance"]["hinf_by_group_physical"] = {"wind": 12.5, "gust": 30.0}
    text = write_report(res, load_config(quick=True), tmp_path, quick=True)["md"].read_text()
    iv = next(line for line in text.splitlines() if line.startswith("- (iv)"))
    assert ("with the iqc pair's bound, holds: gamma with Delta_E against without: 89.49 against 89.41 at m = 0."
            in iv)
    assert "with the eom pair's bound, holds: gamma with Delta_E against without: 89.45 against 89.41" in iv
    assert ("Not checked where there is no pair of verified gammas: at m = 1, 2, the IQC analysis did not run "
            "for them (iqc.ms); at m = 6, the analysis with Delta_E ended 'timeout', the one without 'verified'"
            in iv)
    assert "| 2 | 0.0005 | 0.0011 | 0.001 | 0.0011 | 0.0001 | 32 | 36 | 3 (3; epochs) | 2.0 |" in text
    assert ("The CFNN starts from the PCA reduction and keeps its best validation epoch, so its V_L is at most "
            "PCA's. Training lowered it at m = 1 (by 45.45 %); at m = 2 no epoch beat the start, so the CFNN is "
            "the PCA reduction there. The affine PCA reaches a lower V_L at m = 2") in text
    assert "- **PCA**: the linear reduction the CFNN starts from" in text
    assert "| gust | 3.25 | 30 |" in text and "physical units used before" not in text


def test_falsification_plot_keeps_its_legend_off_the_curves_and_shows_small_and_tiny_values():
    res = results()
    res["sandwich"]["curve"] = [1.67383, 1.67383, 1.67393]          # a change of 1e-4
    fig = plot_falsification(plt, res)
    eom, iqc, sandwich = fig.axes
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["m = 0", "m = 1", "m = 2", "m = 6", "cmaes (the falsifier)",
                      "Monte Carlo (same budget)"]
    assert eom.get_yscale() == "log"         # eom bounds from 0.0101 to 0.1235: Monte Carlo's curves visible
    assert sandwich.yaxis.get_major_formatter().get_useOffset() is False
    low, high = sandwich.get_ylim()
    assert low == pytest.approx(0.95 * 1.67393) and high == pytest.approx(1.05 * 1.67393)
    plt.close(fig)


def _with_delta_e(res: dict, m: int, label: str, gamma: float | None, status: str = "verified",
                  lower: float | None = 2.0) -> None:
    res["iqc"][f"{m}-{label}"] = _iqc(gamma, status, beta=0.1, lower=lower, setting=label)


def test_finding_vi_recommends_the_smallest_delta_within_ten_percent_of_the_least():
    res = results()
    for label in ("eom", "iqc"):     # the paper's Table III with Delta_E: 12.13, 6.72, 6.84, 7.19
        for m, gamma in zip((0, 1, 2, 6), (12.13, 6.72, 6.84, 7.19)):
            _with_delta_e(res, m, label, gamma)
    vi = findings(res)["vi_recommended_lft"]
    assert vi["recommended"] == {"eom": 1, "iqc": 1} and vi["decided"] == {"eom": True, "iqc": True}
    assert ("with the eom pair's bound: m = 1 (Delta size 16): its gamma 6.72 is within 10% of the least, 6.72 "
            "at m = 1; verified within it also m = 2, 6, with larger Deltas") in vi["text"]
    _with_delta_e(res, 0, "iqc", 7.3)            # within 7.392: the linearised model (no Delta) suffices
    vi = recommendation(res)
    assert vi["recommended"] == {"eom": 1, "iqc": 0}


def test_finding_vi_says_what_an_unverified_analysis_leaves_open():
    res = results()           # m = 0 verified 89.45 (eom), m = 6 timed out with the frozen lower bound 80
    eom = recommendation(res)["per_setting"]["eom"]
    assert eom["decided"] is False and eom["recommended"] == 0 and eom["undecided"] == [6]
    assert ("the verified gammas point to m = 0 (Delta size 0): its gamma 89.45 is within 10% of the least, 89.45 "
            "at m = 0; not decided, since m = 6 (timeout; frozen lower bound 80) could still be verified") \
        in eom["text"]
    for label in ("eom", "iqc"):        # 85 x 1.1 > 89.49: no gamma of m = 6 can displace m = 0
        _with_delta_e(res, 6, label, None, "timeout", lower=85.0)
    vi = recommendation(res)
    assert vi["decided"] == {"eom": True, "iqc": True} and vi["recommended"] == {"eom": 0, "iqc": 0}
    assert "m = 6 (timeout, but its frozen lower bound 85 rules it out)" in vi["text"]
    for label in ("eom", "iqc"):
        _with_delta_e(res, 0, label, None, "infeasible")
    vi = recommendation(res)
    assert vi["recommended"] == {"eom": None, "iqc": None}
    assert "with the iqc pair's bound, no gamma was verified (m = 0 infeasible; m = 6 timeout)" in vi["text"]


def test_table_iii_flags_a_gamma_below_its_lower_bound_and_the_box_curve_is_reported(tmp_path):
    res = results()
    res["iqc"]["0-nominal"] = _iqc(88.0, lower=89.0)
    res["box_curve"] = {0: [_iqc(g, lower=lb, scale=s) for s, g, lb in ((0.5, 3.0, 2.0), (1.0, 89.41, 89.0))],
                        6: [_iqc(None, "timeout", lower=40.0, scale=0.5), _iqc(771.4, lower=80.0)]}
    text = write_report(res, load_config(quick=True), tmp_path, quick=True)["md"].read_text()
    assert "Inconsistent: the verified gamma of 0-nominal lies below its frozen lower bound" in text
    assert "## gamma against the size of the certified box" in text
    assert "| m | scale 0.5 | scale 1 |" in text
    assert "| 0 | 2 <= 3 | 89 <= 89.41 |" in text and "| 6 | 40 <= (timeout) | 80 <= 771.4 |" in text
    assert "the error envs end a run whose model scheduling leaves the box" in text
    assert (tmp_path / "box_curve.png").stat().st_size > 0
    fig = plot_box_curve(plt, res)
    assert fig.axes[0].get_yscale() == "log"                 # 2 to 771: decades
    assert "m = 6: frozen lower bound" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    plt.close(fig)
