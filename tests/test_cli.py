"""What a user of the commands sees: checks before any work, one-line errors, Ctrl-C, quick studies.

The unwritable output path is a path under a regular file (``<file>/sub``): unlike a chmod, it
also stops root. Each command must fail with exit status 2 and one ``error:`` line, before it
computes (the patched work function would raise if it were reached).
"""

from __future__ import annotations

import importlib
import json
import logging
import time
import tomllib

import pytest

from agents import benchmark, train
from lftgym.systems.uas import flight
from pipeline.cfnn import __main__ as cfnn_cli
from pipeline.study import command as study_cli
from pipeline.study.config import load_config

trim = importlib.import_module("lftgym.systems.uas.trim")   # the package exports the function trim


class Reached(AssertionError):
    """The command got to its work although it should have stopped before."""


def _never(*args, **kwargs):
    raise Reached("the command computed before checking its output path")


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.fixture
def blocked(tmp_path):
    """An output path that cannot be created: a folder under a regular file."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    return blocker / "sub"


def _one_error_line(err: str, *words: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], lines[0]


COMMANDS = ["flight", "benchmark", "train", "cfnn", "pipeline"]


def _command(command: str, out, work, monkeypatch):
    """The entry point and arguments of ``command`` writing to ``out``, with every command's work
    function replaced by ``work``."""
    monkeypatch.setattr(flight, "run_flight", work)
    monkeypatch.setattr(benchmark, "run_problem", work)
    monkeypatch.setattr("agents.rl.RLAgent.run", work)
    monkeypatch.setattr("pipeline.cfnn.study.uas_case", work)
    monkeypatch.setattr("pipeline.study.study.Study.run", work)
    return {"flight": (flight.main, ["--out", str(out)]),
            "benchmark": (benchmark.main, ["--quick", "--out", str(out)]),
            "train": (train.main, ["--episodes", "2", "--out", str(out)]),
            "cfnn": (cfnn_cli.main, ["--quick", "--out", str(out / "rows.json")]),
            "pipeline": (study_cli.main, ["--quick", "--system", "pendulum", "--out", str(out)])}[command]


@pytest.mark.parametrize("command", COMMANDS)
def test_unwritable_out_fails_before_computing(command, blocked, monkeypatch, capsys):
    main, args = _command(command, blocked, _never, monkeypatch)
    assert main(args) == 2
    _one_error_line(capsys.readouterr().err, "cannot write", str(blocked.parent))


@pytest.mark.parametrize("command", COMMANDS)
def test_ctrl_c_ends_with_one_line_saying_what_was_saved(command, tmp_path, monkeypatch, capsys):
    main, args = _command(command, tmp_path / "out", _interrupt, monkeypatch)
    assert main(args) == 130
    err = capsys.readouterr().err
    last = [line for line in err.splitlines() if line.strip()][-1]
    assert last.startswith("interrupted: ") and ("saved" in last or "stored" in last), err
    assert "Traceback" not in err


@pytest.mark.parametrize("airspeed, words", [("0", ("airspeed", "positive")), ("nan", ("NaN",)),
                                             ("5", ("no trim", "stall"))])
def test_trim_mistakes_are_one_line(airspeed, words, capsys):
    assert trim.main(["--airspeed", airspeed]) == 2
    _one_error_line(capsys.readouterr().err, *words)


def test_train_rejects_unknown_algo_kwargs_before_training(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("agents.rl.RLAgent.run", _never)
    assert train.main(["--episodes", "2", "--algo-kwargs", '{"n_stepz": 8}', "--out", str(tmp_path)]) == 2
    _one_error_line(capsys.readouterr().err, "n_stepz", "n_steps")


def test_cfnn_m_out_of_range_fails_before_the_flights(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("pipeline.cfnn.study.uas_flights", _never)
    assert cfnn_cli.main(["--quick", "--m", "9", "--out", str(tmp_path / "rows.json")]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("error: reduced sizes [9]") and "l = 6" in err
    assert not (tmp_path / "rows.json").exists()


@pytest.mark.parametrize("toml, words", [
    ("[iqc]\nms = [0, 99]\n", ("iqc.ms [99]", "l <= 9")),
    ("[iqc]\nms = [0, -1]\n", ("iqc.ms[1]", "-1")),
    ("[coverage]\nbudget = -4\n", ("coverage.budget", "-4")),
    ("[error_gain]\nbudget = 0\n", ("error_gain.budget",)),
    ("[cfnn]\nms = [9]\n", ("cfnn.ms [9]", "below l")),
    ("[system]\nairspeed = 5.0\n", ("no trim",)),
])
def test_settings_out_of_range_are_rejected_before_the_first_stage(toml, words, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("pipeline.study.study.Study.run", _never)
    config = tmp_path / "bad.toml"
    config.write_text(toml)
    out = tmp_path / "out"
    assert study_cli.main(["--quick", "--config", str(config), "--out", str(out)]) == 2
    _one_error_line(capsys.readouterr().err, *words)
    assert not (out / "cache").exists()


@pytest.mark.parametrize("system", ["pendulum", "duffing"])
def test_quick_study_runs_on_every_small_system(system, tmp_path, capsys):
    out = tmp_path / system
    assert study_cli.main(["--quick", "--system", system, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    # the settings go to a file, not to the terminal; the log names the file
    assert "[pnlss]" not in captured.out and "[pnlss]" not in captured.err
    assert str(out / "settings.toml") in captured.err
    written = tomllib.loads((out / "settings.toml").read_text())
    assert written["system"]["name"] == system
    assert captured.out.strip().endswith("0 loaded from the cache)")
    text = (out / "report.md").read_text()
    assert "Quick configuration" in text
    assert "None" not in text and "{" not in text and "}" not in text
    report = json.loads((out / "report.json").read_text())
    assert report["configuration"]["name"] == "quick" and report["configuration"]["changed"] == []
    assert report["choice"]["chosen"] == [0, 1]
    assert {f"{m}-{label}" for m in (0, 1) for label in ("nominal", "eom", "iqc")} == set(report["iqc"])


def test_quick_configuration_of_the_uas_passes_the_checks():
    config = load_config(quick=True)
    study_cli.check_before_run(config)       # builds the case (trim) and bounds l: no error
    assert config.cfnn.ms == [2, 1] and config.iqc.ms == [0]
    for system in ("pendulum", "duffing"):
        small = load_config(quick=True, overrides={"system": {"name": system}})
        study_cli.check_before_run(small)
        assert small.cfnn.ms is None and small.iqc.ms is None


def test_a_long_stage_gets_a_heartbeat_line(monkeypatch, capsys):
    monkeypatch.setattr(study_cli, "HEARTBEAT_S", 0.2)
    log = logging.getLogger("lftgym.pipeline")
    with study_cli._Progress():
        log.info("stage %s: started", "coverage")
        time.sleep(1.5)
        log.info("stage %s: done in %.1f s", "coverage", 1.5)
        time.sleep(1.2)                       # nothing running: no heartbeat
    err = capsys.readouterr().err.splitlines()
    beats = [line for line in err if "still working" in line]
    assert beats and all("coverage (" in line for line in beats)
    assert "still working" not in err[-1] and err[-1].endswith("stage coverage: done in 1.5 s")
