"""Every study setting refused with one line when it is wrong: a fuzz over the fields of the config
dataclasses (wrong types and values out of any range), then one end-to-end command case per kind
of mistake (``python -m pipeline --config FILE``: one ``error:`` line, exit status 2), the
``lftgym lpv`` options and an output folder that stops being writable during the study."""

from __future__ import annotations

import dataclasses
import errno
import math
import subprocess
import sys
import types
import typing

import pytest

from lftgym.errors import ConfigError
from pipeline.study import command as study_cli
from pipeline.study import lpv_study
from pipeline.study.config import StudyConfig, load_config


def _fields() -> list[tuple[str, typing.Any]]:
    """``(section.field, annotation)`` of every setting."""
    out = []
    for section in dataclasses.fields(StudyConfig):
        cls = typing.get_type_hints(StudyConfig)[section.name]
        hints = typing.get_type_hints(cls)
        out += [(f"{section.name}.{f.name}", hints[f.name]) for f in dataclasses.fields(cls)]
    return out


def _kinds(annotation) -> set[str]:
    """The plain types a setting takes: 'int', 'float', 'str', 'bool', 'list[int]', ..."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return set().union(*(_kinds(a) for a in typing.get_args(annotation) if a is not type(None)))
    if typing.get_origin(annotation) is list:
        return {f"list[{typing.get_args(annotation)[0].__name__}]"}
    return {annotation.__name__}


#: values that no setting of a kind accepts: wrong types, NaN and inf, negative counts and seeds
#: (every integer setting is a count, a size, an index or a seed), names no setting knows
BAD = {"int": ["x", 1.5, True, -1, [1]], "float": ["x", math.nan, math.inf, True, [1.0]],
       "str": [3, True, "NOPE", ["a"]], "bool": [1, "yes", 0.0],
       "list[int]": [[1.5], "1", [-1], [True]], "list[str]": [[1], "p"], "list[float]": [["a"], [math.nan], 1.0]}


def _cases() -> list[tuple[str, typing.Any]]:
    cases = []
    for key, annotation in _fields():
        kinds = _kinds(annotation)
        for kind in kinds:
            for value in BAD[kind]:
                ok_elsewhere = any(_fits(value, other) for other in kinds - {kind})
                if not ok_elsewhere:
                    cases.append((key, value))
    return cases


def _fits(value, kind: str) -> bool:
    """Whether ``value`` has the type of ``kind`` (then it is no wrong type for a union setting)."""
    return {"int": isinstance(value, int) and not isinstance(value, bool),
            "float": isinstance(value, (int, float)) and not isinstance(value, bool), "str": isinstance(value, str) and value != "NOPE"}.get(kind, False)


def test_every_setting_has_a_fuzz_case():
    keys = {key for key, _ in _cases()}
    assert keys == {key for key, _ in _fields()} and len(keys) > 60


@pytest.mark.parametrize("key, value", _cases(), ids=lambda v: repr(v)[:24])
def test_a_bad_value_of_any_setting_is_refused_naming_it(key, value):
    section, name = key.split(".")
    with pytest.raises(ConfigError) as caught:
        load_config(overrides={section: {name: value}})
    assert key in str(caught.value), str(caught.value)


def test_the_presets_pass_and_a_valid_change_is_kept():
    for quick in (False, True):
        for system in ("uas", "pendulum", "duffing"):
            load_config(quick=quick, overrides={"system": {"name": system}})
    assert load_config(overrides={"iqc": {"eps": 1e-6}, "pnlss": {"sigma": 0.5}}).iqc.eps == 1e-6


@pytest.mark.parametrize("overrides, words", [
    ({"iqc": {"solver": "NOPE"}}, "iqc.solver 'NOPE' is unknown or not an installed SDP solver"),
    ({"iqc": {"solver": "OSQP"}}, "iqc.solver 'OSQP' is unknown or not an installed SDP solver"),
    ({"iqc": {"solver": "IPM", "method": "kyp"}}, "frequency route only"),
    ({"iqc": {"poles": [0.5, 0.5]}}, "must be distinct"),
    ({"iqc": {"delta_e": ["eom"]}, "error_gain": {"pairs": ["iqc"]}}, r"iqc.delta_e \['eom'\] must name distinct"),
    ({"iqc": {"delta_e": ["iqc", "iqc"]}}, "must name distinct error pairs"),
    ({"iqc": {"box_scales": [0.5, 0.5]}}, r"iqc.box_scales \[0.5, 0.5\] must be distinct"),
    ({"envelope": {"names": ["p"], "lower": [0.0], "upper": []}}, "equal lengths"),
    ({"pnlss": {"samples": 10**9}}, "the pnlss stage would need about"),
    ({"error_gain": {"horizon_s": 1e7}}, "the error_gain stage would need about"),
    ({"coverage": {"budget": 10**8, "database": None, "n_segments": 100}}, "the coverage stage would need"),
    ({"iqc": {"grid": 10**7}}, "the iqc stage would need about"),
])
def test_settings_checked_against_each_other_the_solvers_and_the_memory(overrides, words):
    with pytest.raises(ConfigError, match=words):
        load_config(overrides=overrides)


# ---------------------------------------------------------------------------------- the commands
def _one_error_line(err: str, *words: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("toml, words", [
    ("[iqc]\nsolver = \"NOPE\"\n", ("iqc.solver 'NOPE'",)),
    ("[iqc]\neps = nan\n", ("iqc.eps must be a finite number",)),
    ("[coverage]\nn_segments = 1.5\n", ("coverage.n_segments must be an integer, got float 1.5",)),
    ("[pnlss]\nseed = -1\n", ("pnlss.seed must be a non-negative integer",)),
    ("[cfnn]\nseed = \"x\"\n", ("cfnn.seed must be an integer",)),
    ("[pnlss]\nsamples = 1000000000\n", ("the pnlss stage would need about", "pnlss.samples")),
    ("[coverage]\nbins = 2000\n", ("coverage.bins = 2000", "selection variables")),
    ("[lpv]\norder = [\"u\", \"nope\"]\n", ("lpv.order ['nope']",)),
    ("[system]\nname = \"pendulum\"\n[error_gain]\nsignals = [\"wind\"]\n", ("error_gain.signals ['wind']",)),
    ("[iqc]\nnope = 1\n", ("unknown key(s) 'nope' in [iqc]",)),
])
def test_each_kind_of_mistake_in_a_settings_file_is_one_line(toml, words, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("pipeline.study.study.Study.run", _never)
    config = tmp_path / "settings.toml"
    config.write_text(toml)
    assert study_cli.main(["--quick", "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    _one_error_line(capsys.readouterr().err, *words)


def _never(*args, **kwargs):
    raise AssertionError("the study ran although its settings are wrong")


def test_a_binary_file_or_a_folder_as_settings_is_one_line(tmp_path, capsys):
    binary = tmp_path / "weights.bin"
    binary.write_bytes(bytes(range(256)))
    assert study_cli.main(["--config", str(binary), "--print-config"]) == 2
    _one_error_line(capsys.readouterr().err, "is not a text file")
    assert study_cli.main(["--config", str(tmp_path), "--print-config"]) == 2
    _one_error_line(capsys.readouterr().err, "is a folder")


def test_the_command_itself_prints_one_line_and_exits_2(tmp_path):
    config = tmp_path / "settings.toml"
    config.write_text("[iqc]\neps = nan\n")
    run = subprocess.run([sys.executable, "-m", "pipeline", "--config", str(config), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    _one_error_line(run.stderr, "iqc.eps must be a finite number, got nan")
    assert not (tmp_path / "o").exists()            # refused before the output folder is made


def test_an_output_folder_that_stops_being_writable_is_one_line(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"

    def read_only(*args, **kwargs):      # the folder turned read-only while the last stage ran
        raise PermissionError(errno.EACCES, "Permission denied", str(out / "report.json"))

    monkeypatch.setattr("pipeline.study.study.Study.run", lambda self: {})
    monkeypatch.setattr("pipeline.study.report.write_report", read_only)
    assert study_cli.main(["--quick", "--system", "pendulum", "--out", str(out)]) == 2
    err = capsys.readouterr().err            # the progress lines of the run, then the error
    assert "Traceback" not in err and sum(line.startswith("error: ") for line in err.splitlines()) == 1
    _one_error_line(err.splitlines()[-1], "cannot write", "report.json", "Permission denied",
                    "run the same command again")


@pytest.mark.parametrize("argv, words", [
    (["--samples", "0"], "--samples must be an integer in [2, inf), got 0"),
    (["--degree", "0"], "--degree must be an integer in [2, inf), got 0"),
    (["--dt", "0"], "--dt must lie in (0, inf), got 0"),
    (["--dt", "nan"], "--dt must be a finite number, got nan"),
    (["--seed", "-1"], "--seed must be a non-negative integer"),
    (["--system", "duffing", "--samples", "1000000000"], "would need about"),
])
def test_lpv_options_are_one_line(argv, words, monkeypatch, capsys):
    monkeypatch.setattr(lpv_study, "run", _never)
    assert lpv_study.main(argv) == 2
    _one_error_line(capsys.readouterr().err, words)


def test_print_config_of_a_small_system_leaves_out_the_uas_settings(capsys):
    assert study_cli.main(["--print-config", "--system", "duffing"]) == 0
    text = capsys.readouterr().out
    assert "airspeed" not in text.split("\n", 1)[1] and "banded_white" not in text.split("\n", 1)[1]
    assert text.startswith("# settings of the UAS case only") and "[iqc]" in text
    assert study_cli.main(["--print-config"]) == 0
    assert "airspeed = 25.0" in capsys.readouterr().out
