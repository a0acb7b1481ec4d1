"""The report for a reader (pipeline.study.report) on results of the study's shape, made up here.

The fixture has the shape of ``Study.run``'s results: two error pairs per m (``eom``, ``iqc``)
with counts of invalid runs, the sandwich, IQC entries verified, not analysed and timed out.
"""

from __future__ import annotations

import copy
import json

import matplotlib
import numpy as np
import pytest

from pipeline.study.config import load_config
from pipeline.study.findings import findings
from pipeline.study.plots import plot_coverage, plot_falsification, plot_gamma
from pipeline.study.report import configuration, write_report
from pipeline.study.results import delta_e_bound

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

NO_INVALID = {"total": 0, "left_envelope": 0, "scheduling": 0, "diverged": 0}


def _pair(bound: float, mc: float, invalid: dict | None = None) -> dict:
    curve = list(np.linspace(0.5, 1.0, 8) * bound)
    return {"agent": "cmaes", "budget": 8, "agent_bound": bound, "agent_curve": curve, "agent_seconds": 1.25,
            "agent_simulations": 8, "agent_invalid": invalid or dict(NO_INVALID), "mc_bound": mc,
            "mc_curve": list(np.linspace(0.4, 1.0, 8) * mc), "mc_seconds": 0.5, "mc_simulations": 8,
            "mc_invalid": dict(NO_INVALID)}


def _iqc(gamma: float | None, status: str = "verified", beta: float | None = None) -> dict:
    return {"gamma": gamma, "verified": status == "verified", "status": status,
            "message": "" if status == "verified" else f"no result ({status})", "lmi_dim": 18,
            "seconds": 0.7, "beta": beta}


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
        "iqc": {"0-nominal": _iqc(89.41), "0-error": _iqc(89.49, beta=0.22),
                "6-nominal": _iqc(771.4), "6-error": _iqc(None, "timeout", beta=0.055)},
        "models": {m: {"delta_size": {0: 0, 1: 16, 2: 33, 6: 35}[m], "block_sizes": {}, "bounds": {}} for m in ms},
        "disturbance": {"channels": ["wind_n", "gust_u"], "units": ["m/s", "unit Dryden intensity"],
                        "scale": [1.0, 1.5], "hinf_by_group": {"wind": 12.5, "gust": 3.25}},
        "stages": {"linearize": {"seconds": 0.01, "from_cache": False},
                   "cfnn-m1": {"seconds": 10.0, "from_cache": True, "time_limited": True}},
    }
    return {k: v for k, v in res.items() if k != "iqc"} | {"iqc": {k: v for k, v in res["iqc"].items()
                                                                     if int(k.split("-")[0]) in ms}}


def test_beta_is_the_larger_bound_of_the_iqc_pair():
    entry = results()["error_gain"][1]
    assert delta_e_bound(entry) == pytest.approx(0.275)        # Monte Carlo's 1.1 x 0.25, not the eom pair's
    entry["iqc"].pop("mc_bound")
    assert delta_e_bound(entry) == 0.25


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
    # Table II: both pairs with the invalid runs; Table III: a dash and the status, never None
    assert "| 0 | 0 | eom | 0.1235 | 0.1111 | 8 | 3 (2 left H, 1 rho/mu out of the IQC bounds) / 0 |" in text
    assert "| 0 | 0 | iqc | 0.2 | 0.22 | 8 | 0 / 0 |" in text
    assert "| 6 | - | 771.4 | timeout / verified |" in text
    assert "| 1 | - | - | not analysed / not analysed |" in text
    assert "| wind_n | m/s | 1 |" in text and "| gust | 3.25 |" in text
    assert "over a horizon of 120 s in 3 simulations (1 (1 left H) of them cut short" in text
    assert "||x_bar|| / ||d|| = 0.9071" in text
    report = json.loads(paths["json"].read_text())
    assert report["error_gain"]["0"]["eom"]["agent_bound"] == 0.123456789      # full data kept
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
    res["iqc"]["0-error"] |= {"above_grid_solution": True,
                              "message": "verified with gamma^2 raised 0.98% above the last round's grid solution"}
    config = load_config(quick=True)
    text = write_report(res, config, tmp_path, quick=True)["md"].read_text()
    assert "Gammas verified only above their grid solution" in text
    assert "- 0-error: verified with gamma^2 raised 0.98% above the last round's grid solution" in text
    plain = write_report(results(), config, tmp_path / "plain", quick=True)["md"].read_text()
    assert "Gammas verified only above" not in plain


def test_finding_iv_blames_a_loose_verification_not_the_solver():
    res = results()
    res["iqc"]["0-nominal"] |= {"above_grid_solution": True, "gamma_grid": 88.5}
    res["iqc"]["0-error"] |= {"gamma": 89.0, "gamma_grid": 88.9}
    iv = findings(res)["iv_gamma_with_error_at_least_without"]
    assert iv["holds"] is False
    assert "verified only above its grid solution" in iv["reason"] and "88.9 against 88.5 at m = 0" in iv["reason"]
    assert "solver accuracy" not in iv["reason"]
    res["iqc"]["0-nominal"]["above_grid_solution"] = False
    res["iqc"]["0-error"]["above_grid_solution"] = True   # a raised gamma with Delta_E explains nothing
    assert "solver accuracy problem at m = 0" in findings(res)["iv_gamma_with_error_at_least_without"]["reason"]
    res["iqc"]["0-error"]["above_grid_solution"] = False
    assert "solver accuracy problem at m = 0" in findings(res)["iv_gamma_with_error_at_least_without"]["reason"]


def test_report_sentences_say_why_and_compare_the_cfnn_with_its_pca_start(tmp_path):
    res = results()
    res["cfnn"][0] |= {"val_loss": res["cfnn"][0]["pca_val_loss"], "affine_pca_val_loss": 1e-4}   # m = 2
    res["cfnn"][1] |= {"affine_pca_val_loss": 5e-3}                                                # m = 1
    res["disturbance"]["hinf_by_group_physical"] = {"wind": 12.5, "gust": 30.0}
    text = write_report(res, load_config(quick=True), tmp_path, quick=True)["md"].read_text()
    iv = next(line for line in text.splitlines() if line.startswith("- (iv)"))
    assert "holds: gamma with Delta_E against without: 89.49 against 89.41 at m = 0." in iv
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
