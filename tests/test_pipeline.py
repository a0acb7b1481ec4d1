"""The pipeline script end to end on a small system, its cache, and its errors (tiny budgets)."""

from __future__ import annotations

import json
import logging
import shutil
import time
import tomllib

import numpy as np
import pytest

from lftgym.envelope import Envelope
from lftgym.errors import ConfigError, SolverError
from lftgym.linearize import linearize
from lftgym.system import NonlinearSystem
from lftgym.systems.small import SmallSystem
from pipeline.iqc.hinf import hinf_norm
from pipeline.study.command import main
from pipeline.study.config import load_config
from pipeline.study.report import write_report
from pipeline.study.study import Study

TINY = {"pnlss": {"samples": 200},
        "coverage": {"budget": 12, "database": 12, "n_segments": 2, "segment_steps": 20},
        "cfnn": {"ms": [1], "epochs": 1, "patience": 1, "batch_size": 32},
        "error_gain": {"budget": 16, "sandwich_budget": 16, "horizon_s": 2.0, "segment_s": 1.0},
        "iqc": {"ms": None, "method": "frequency", "timeout_s": 60.0, "box_scales": [0.5, 1.0]}}


def two_masses() -> SmallSystem:
    """Two damped Duffing oscillators coupled by a linear spring: two scheduling parameters (q1, q2)."""

    def f(x, u):
        q1, r1, q2, r2 = (x[..., i] for i in range(4))
        return np.stack([r1, -0.6 * r1 - q1 - q1**3 + 0.5 * (q2 - q1) + u[..., 0],
                         r2, -0.6 * r2 - q2 - q2**3 + 0.5 * (q1 - q2)], axis=-1)

    system = NonlinearSystem(f=f, state_names=("q1", "r1", "q2", "r2"), input_names=("force",),
                             name="two-masses")
    envelope = Envelope({"q1": (-1.0, 1.0), "r1": (-1.5, 1.5), "q2": (-1.0, 1.0), "r2": (-1.5, 1.5),
                         "force": (-1.5, 1.5)})
    return SmallSystem(system, envelope, np.zeros(4), np.zeros(1))


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    config = load_config(quick=True, overrides=TINY)
    study = Study(config, out, small=two_masses())
    results = study.run()
    write_report(results, config, out)
    return config, out, results


def test_report_structure_and_numbers(quick_run):
    config, out, results = quick_run
    report = json.loads((out / "report.json").read_text())
    assert report["lpv"]["params"] == ["q1", "q2"]
    assert report["choice"]["chosen"][0] == 0 and report["choice"]["chosen"][-1] == 2
    rows = report["cfnn"]
    assert [r["m"] for r in rows] == [1]
    assert rows[0]["train_loss"] > 0 and rows[0]["pca_val_loss"] > 0
    found = report["findings"]
    assert set(found) == {"i_training_loss_grows_as_m_shrinks", "ii_error_bound_shrinks_as_m_grows",
                          "iii_falsification_beats_monte_carlo", "iv_gamma_with_error_at_least_without",
                          "v_sandwich_falsified_gain_below_gamma", "vi_recommended_lft"}
    assert all(item["holds"] in (True, False, None) for item in found.values())
    # (iii) is what the table's numbers say, m by m.
    per_m = found["iii_falsification_beats_monte_carlo"]["per_m"]
    assert found["iii_falsification_beats_monte_carlo"]["holds"] == all(
        v["falsification"] >= v["monte_carlo"] * (1 - 1e-6) for v in per_m.values())
    for m in map(str, report["choice"]["chosen"]):
        assert report["error_gain"][m]["eom"]["same_as"] == "iqc"        # open loop: one pair
        e = report["error_gain"][m]["iqc"]
        assert e["mc_simulations"] == 16 and 8 <= e["agent_simulations"] <= 16   # power: whole iterations
        assert e["agent_bound"] == max(e["agent_curve"])
        assert e["horizon_s"] == pytest.approx(2.0) and e["agent_invalid"]["total"] >= 0
    for name in ("report.md", "falsification.png", "gamma.png", "coverage.png", "cfnn_loss.png"):
        assert (out / name).stat().st_size > 0
    assert "stage pnlss: done" in (out / "study.log").read_text()


def test_every_gamma_has_its_setting_and_lower_bound_and_the_box_curve(quick_run):
    """Table III's entries: without Delta_E and with each pair's bound, each beside the frozen bound of its
    m (one per m: Delta_E at 0 is admissible for all three), every verified gamma above it."""
    config, out, results = quick_run
    report = json.loads((out / "report.json").read_text())
    for m in results["choice"]["chosen"]:
        entries = {label: results["iqc"][f"{m}-{label}"] for label in ("nominal", "eom", "iqc")}
        assert [e["delta_e"] for e in entries.values()] == [None, "eom", "iqc"]
        beta = {p: max(results["error_gain"][m][p]["agent_bound"], results["error_gain"][m][p]["mc_bound"])
                for p in ("eom", "iqc")}
        assert entries["eom"]["beta"] == beta["eom"] and entries["iqc"]["beta"] == beta["iqc"]
        lower = {e["lower_bound"] for e in entries.values()}
        assert len(lower) == 1 and results["stages"][f"frozen-m{m}"]["seconds"] > 0
        for e in entries.values():
            assert e["lower_bound"] > 0 and e["lower_bound_status"] == "computed"
            if e["verified"]:     # no certificate can lie below a frozen gain (to the analysis' accuracy)
                assert e["gamma"] >= e["lower_bound"] * (1 - 1e-6) and e["ratio"] == e["gamma"] / e["lower_bound"]
        assert report["iqc"][f"{m}-iqc"]["lower_bound_point"].keys() == set(results["models"][m]["block_sizes"])
        curve = results["box_curve"][m]
        assert [e["box_scale"] for e in curve] == [0.5, 1.0]
        assert curve[1]["gamma"] == entries["nominal"]["gamma"]               # scale 1: Table III's analysis
        if results["models"][m]["block_sizes"]:
            assert results["stages"][f"iqc-m{m}-nominal-box0.5"]["seconds"] > 0
        else:                       # m = 0: no parameters, so every box is the data's, analysed once
            assert f"iqc-m{m}-nominal-box0.5" not in results["stages"] and curve[0]["gamma"] == curve[1]["gamma"]
    assert any(not results["models"][m]["block_sizes"] for m in results["box_curve"])
    assert (out / "box_curve.png").stat().st_size > 0


def test_linear_gamma_is_the_hinf_norm(quick_run):
    """m = 0 without Delta_E: the IQC gamma of an LTI system is its H-infinity norm (computed apart)."""
    _, _, results = quick_run
    small = two_masses()
    lin = linearize(small.system, small.x0, small.u0).discretize(results["dt"])
    norm, _ = hinf_norm(lin)
    entry = results["iqc"]["0-nominal"]
    assert entry["verified"]
    assert norm * (1 - 1e-6) <= entry["gamma"] <= norm * 1.002
    # its frozen lower bound: the one frozen system there is, the same norm (4000-point sweep and refinement)
    assert entry["lower_bound"] == pytest.approx(norm, rel=1e-6)


def test_second_run_is_served_from_the_cache(quick_run, tmp_path):
    config, out, results = quick_run
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    again = Study(config, copy, small=two_masses()).run()
    assert all(s["from_cache"] for s in again["stages"].values())
    assert again["stages"].keys() == results["stages"].keys()
    assert again["iqc"]["2-iqc"]["gamma"] == results["iqc"]["2-iqc"]["gamma"]
    # the IQC stage's jobs: every iqc- and frozen- stage, all computed in the first run, none in the second
    jobs = [k for k in results["stages"] if k.startswith(("iqc-", "frozen-"))]
    assert results["iqc_stage"]["jobs"] == results["iqc_stage"]["computed"] == len(jobs) > 0
    assert again["iqc_stage"]["jobs"] == len(jobs) and again["iqc_stage"]["computed"] == 0
    assert f"The IQC stage: {len(jobs)} jobs" in (out / "report.md").read_text()


def test_corrupt_stage_is_recomputed(quick_run, tmp_path, caplog):
    config, out, results = quick_run
    copy = tmp_path / "corrupt"
    shutil.copytree(out, copy)
    key = results["stages"]["coverage"]["key"]
    path = copy / "cache" / f"coverage-{key}.pkl"
    path.write_bytes(path.read_bytes()[:-20] + b"garbage")
    with caplog.at_level(logging.WARNING, logger="lftgym.pipeline"):
        again = Study(config, copy, small=two_masses()).run()
    assert "corrupt" in caplog.text and "coverage" in caplog.text
    assert not again["stages"]["coverage"]["from_cache"]
    # Same settings, same key: the stages downstream are still served from the cache.
    assert again["stages"]["coverage"]["key"] == key
    assert again["stages"]["selection"]["from_cache"]
    assert again["coverage"]["spreads"] == results["coverage"]["spreads"]


def test_unknown_key_and_wrong_type_name_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[pnlss]\ndegre = 3\n")
    with pytest.raises(ConfigError, match="degre"):
        load_config(bad)
    bad.write_text('[pnlss]\nsamples = "many"\n')
    with pytest.raises(ConfigError, match="pnlss.samples"):
        load_config(bad)
    bad.write_text('[system]\nname = "rocket"\n')
    with pytest.raises(ConfigError, match="system.name"):
        load_config(bad)
    assert main(["--config", str(bad), "--out", str(tmp_path / "x")]) == 2


def test_unwritable_out_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["--quick", "--system", "pendulum", "--out", str(blocker / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_print_config_is_valid_toml_with_the_quick_preset(capsys):
    assert main(["--print-config", "--quick", "--system", "duffing"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)
    assert printed["system"]["name"] == "duffing"
    assert printed["pnlss"]["samples"] == load_config(quick=True).pnlss.samples != load_config().pnlss.samples


class FailingStudy(Study):
    """Its analyses fail (a class of this module: the analysis' child process imports it)."""

    def _iqc(self, case, model, bounds, beta):
        raise SolverError("the solver broke down (injected)")


class InfeasibleStudy(Study):
    """Its analyses report infeasible at once."""

    def _iqc(self, case, model, bounds, beta):
        return {"gamma": None, "verified": False, "status": "infeasible", "message": "", "lmi_dim": 3,
                "seconds": 0.1, "beta": beta, "delta_size": model["lft"].size, "n_states": model["lft"].nx}


class StuckStudy(Study):
    """Its analyses never return within the limit."""

    def _iqc(self, case, model, bounds, beta):
        time.sleep(600)


def test_failed_analysis_is_reported_not_stored(quick_run, tmp_path):
    config, out, results = quick_run
    copy = tmp_path / "failing"
    shutil.copytree(out, copy)
    changed = load_config(quick=True, overrides={**TINY, "iqc": {**TINY["iqc"], "grid": 11}})   # new keys
    again = FailingStudy(changed, copy, small=two_masses()).run()
    entry = again["iqc"]["0-nominal"]
    assert entry["status"] == "failed" and entry["gamma"] is None
    assert "iqc-m0-nominal" in entry["message"] and "injected" in entry["message"]
    assert "iqc-m0-nominal" not in again["stages"]            # not stored: a rerun tries again
    assert again["stages"]["error-m0"]["from_cache"]           # upstream stages untouched
    write_report(again, changed, copy)
    report = json.loads((copy / "report.json").read_text())
    assert report["findings"]["iv_gamma_with_error_at_least_without"]["gamma"]["0"]["status_without"] == "failed"


def test_infeasible_analysis_without_error_block_implies_infeasible_with_it(quick_run, tmp_path):
    config, out, _ = quick_run
    copy = tmp_path / "implied"
    shutil.copytree(out, copy)
    changed = load_config(quick=True, overrides={**TINY, "iqc": {**TINY["iqc"], "grid": 7}})   # new keys
    again = InfeasibleStudy(changed, copy, small=two_masses()).run()
    for key, entry in again["iqc"].items():
        assert entry["status"] == "infeasible" and entry["gamma"] is None
        ran = f"iqc-m{key}" in again["stages"]
        if key.endswith("-nominal"):       # the fake ran, with beta None
            assert ran and entry["lmi_dim"] == 3 and entry["beta"] is None
        else:                              # not run: implied
            assert not ran and entry["lmi_dim"] is None
            assert "implied" in entry["message"] and entry["beta"] is not None


def test_analysis_past_its_time_limit_is_stopped_and_recorded(quick_run, tmp_path):
    config, out, _ = quick_run
    copy = tmp_path / "slow"
    shutil.copytree(out, copy)
    slow = load_config(quick=True, overrides={**TINY, "iqc": {**TINY["iqc"], "timeout_s": 0.5, "grid": 9}})
    start = time.perf_counter()
    again = StuckStudy(slow, copy, small=two_masses()).run()
    assert time.perf_counter() - start < 120       # the children were stopped, not waited for
    for key, entry in again["iqc"].items():
        assert entry["status"] == "timeout" and entry["gamma"] is None
        assert not again["stages"][f"iqc-m{key}"]["from_cache"]   # stored: a rerun reads it


@pytest.mark.parametrize("overrides, message", [
    ({"error_gain": {"horizon_s": 4.0, "segment_s": 5.0}}, "shorter than one segment"),
    ({"error_gain": {"horizon_s": -1.0}}, "error_gain.horizon_s must lie in"),
    ({"error_gain": {"pairs": ["iqc", "full"]}}, "error_gain.pairs"),
    ({"error_gain": {"pairs": ["eom"]}}, "uses the iqc pair"),
])
def test_error_gain_settings_are_checked_before_any_stage(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=overrides)


def test_uas_error_env_segments_and_channels():
    """The default UAS error env: 60 s in 12 segments of 5 s, every channel of d, boxes from H's edge."""
    from pipeline.study.cases import make_case
    case = make_case(load_config())
    env = case.gain_env(load_config().error_gain)
    assert (env.n_segments, env.segment_steps, env.horizon * case.dt) == (12, 250, pytest.approx(60.0))
    assert env.signals.names == case.loop.disturbance_names and env.param_dim == 12 * 18
    np.testing.assert_allclose(env.signals.upper, env.pair.edge / np.sqrt(18))
    with pytest.raises(ConfigError, match="not channels of the UAS disturbance"):
        case.gain_env(load_config(overrides={"error_gain": {"signals": ["gust"]}}).error_gain)


def test_a_frozen_grid_too_large_for_a_model_is_refused_before_the_iqc_stage(quick_run, tmp_path, monkeypatch):
    config, out, _ = quick_run
    copy = tmp_path / "grid"
    shutil.copytree(out, copy)

    def no_job(self, jobs, **kwargs):
        raise AssertionError("an IQC job was scheduled")

    monkeypatch.setattr("pipeline.study.stages.Stages.run_analyses", no_job)
    changed = load_config(quick=True, overrides={**TINY, "iqc": {**TINY["iqc"], "frozen_points_per_axis": 4097}})
    # every chosen m of two masses but m = 0 has at least one parameter: 4097^1 > 4096 points
    with pytest.raises(ConfigError, match=r"iqc.frozen_points_per_axis = 4097 makes a frozen grid of 4097\^1 = 4097"):
        Study(changed, copy, small=two_masses()).run()
