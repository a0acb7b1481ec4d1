"""Settings refused before they cost anything: the agents' settings and seeds fuzzed, and each
command line of ``lftgym workers``, ``benchmark`` and ``train`` given bad values: one
``error: ...`` line, exit status 2, nothing simulated. And the benchmark resumed after Ctrl-C."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest
from test_agents_doubles import QuadraticEnv

import agents
from agents import benchmark, train, workers
from agents.base import CountingEvaluator
from lftgym.errors import ConfigError, LftgymError

BAD_VALUES = ["x", math.nan, math.inf, -math.inf, -1, 0, 1.5, 10**30, None, [], {}, True]
FUZZED = ["monte-carlo", "quasi-random", "cmaes", "staliro-sa", "staliro-ce"]
BASE = {"staliro-sa": {"threshold": 0.5}, "staliro-ce": {"threshold": 0.5}}


def _settings(name: str) -> list[str]:
    cls = type(agents.make(name, **BASE.get(name, {})))
    return [p for p in inspect.signature(cls).parameters]


@pytest.mark.parametrize("name", FUZZED)
def test_every_bad_setting_is_refused_or_runs(name, tmp_path, monkeypatch):
    # a bad value is refused by a ConfigError when the agent is made or before its first
    # simulation, or the run ends normally: never another exception, and never a run that
    # raises after it simulated
    monkeypatch.chdir(tmp_path)  # a value taken as a path (a spill file) lands here
    refused = ran = 0
    for setting in _settings(name):
        for value in BAD_VALUES:
            settings = {**BASE.get(name, {}), setting: value}
            if setting in ("spec", "threshold") and value is not None:
                settings.pop("threshold" if setting == "spec" else "spec", None)
            try:
                agent = agents.make(name, **settings)
            except ConfigError:
                refused += 1
                continue
            env = QuadraticEnv()
            try:
                result = agent.run(env, 12, seed=0)
            except LftgymError as exc:  # refused by the run, before it simulated
                assert isinstance(exc, ConfigError), (setting, value, exc)
                refused += 1
                continue
            assert 1 <= result.n_simulations <= 12 and np.isfinite(result.best_objective), (
                setting, value)
            ran += 1
    assert refused > ran > 0


@pytest.mark.parametrize("seed", [-1, 1.5, "x", True, [0]])
def test_bad_seeds_are_refused_before_a_simulation(seed, monkeypatch):
    monkeypatch.setattr(CountingEvaluator, "evaluate", _never)
    for name in FUZZED:
        with pytest.raises(ConfigError, match=r"seed must be an integer >= 0 or None"):
            agents.make(name, **BASE.get(name, {})).run(QuadraticEnv(), 10, seed=seed)


def test_unknown_agent_settings_name_the_known_ones():
    with pytest.raises(ConfigError, match=r"agent 'cmaes' has no setting 'popsiz'; its settings "
                                          r"are popsize, sigma0"):
        agents.make("cmaes", popsiz=4)
    with pytest.raises(ConfigError, match=r"agent 'ppo' cannot be made|algo_kwargs"):
        agents.make("ppo", algo_kwargs={"n_stepz": 8})


class Reached(AssertionError):
    """A command simulated (or started its workers) although a setting was bad."""


def _never(*args, **kwargs):
    raise Reached("the command went on to compute")


@pytest.fixture
def nothing_runs(monkeypatch):
    """No simulation, no worker process, no training may happen."""
    monkeypatch.setattr(CountingEvaluator, "evaluate", _never)
    monkeypatch.setattr(CountingEvaluator, "record", _never)
    monkeypatch.setattr(workers, "_start", _never)


def _status(main, argv: list[str]) -> int:
    """The exit status of a command (argparse's mistakes end it with SystemExit)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def _one_error_line(capsys, *words: str) -> None:
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err
    for word in words:
        assert word in lines[0], lines[0]


QUAD = "test_agents_doubles:make_quadratic"
WORKERS = [
    (["--storage", "sqlite:///"], "in-memory database"),
    (["--storage", "sqlite://"], "in-memory database"),
    (["--storage", "sqlite:///:memory:"], "in-memory database"),
    (["--storage", "sqlite:///file::memory:?cache=shared&uri=true"], "in-memory database"),
    (["--storage", ":memory:"], "in-memory database"),
    (["--env", "nonexist"], "unknown problem 'nonexist'"),
    (["--env", QUAD, "--env-kwargs", '{"bogus": 1}'], "cannot be made (TypeError"),
    (["--env-kwargs", "{"], "--env-kwargs is not valid JSON"),
    (["--env-kwargs", "[1]"], "--env-kwargs must be a JSON object"),
    (["--out", "/dev/null"], "--out /dev/null is a file"),
    (["--storage", "journal://{tmp}"], "is a folder"),
    (["--popsize", "100000000"], "popsize 100000000 exceeds the budget of 200"),
    (["--popsize", "1"], "popsize must be an integer >= 2"),
    (["--popsize", "x"], "invalid int value"),
    (["--budget", "0"], "--budget must be at least 1"),
    (["--budget", str(10**15)], "of memory"),
    (["--seed", "-1"], "--seed must be at least 0"),
    (["--seed", "1.5"], "invalid int value"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--first-worker", "-1"], "--first-worker must be at least 0"),
    (["--write-interval", "-1"], "--write-interval must be at least 0"),
    (["--write-interval", "nan"], "--write-interval must be at least 0"),
    (["--retry-window", "inf"], "--retry-window must be a number of seconds"),
    (["--retry-window", "nan"], "--retry-window must be a number of seconds"),
    (["--storage", "nowhere"], "unknown storage URL"),
]


@pytest.mark.parametrize("argv, words", WORKERS)
def test_workers_command_lines_refused(argv, words, tmp_path, capsys, nothing_runs):
    base = {"--storage": f"sqlite:///{tmp_path}/w.db", "--study": "w", "--env": "lti-8",
            "--out": str(tmp_path / "out")}
    base.update(dict(zip(argv[::2], argv[1::2])))
    line = [str(v).replace("{tmp}", str(tmp_path)) for kv in base.items() for v in kv]
    assert _status(workers.main, line) == 2
    _one_error_line(capsys, words)


BENCHMARK = [
    (["--agents", "cmaes:popsiz=4"], "agent 'cmaes' has no setting 'popsiz'"),
    (["--agents", "cmaes:popsize=x"], "popsize must be an integer >= 2"),
    (["--agents", "cmaes:patience=-3"], "patience must be an integer >= 1"),
    (["--agents", "cmaes:popsize=100"], "popsize 100 exceeds the budget of 20"),
    (["--agents", "cmaes:sigma0=nan"], "sigma0 must be a finite number"),
    (["--agents", "monte-carlo:batch_size=0"], "batch_size must be an integer >= 1"),
    (["--agents", "quasi-random:method=x"], "method must be one of"),
    (["--agents", "staliro-ce:population=1"], "population must be an integer >= 2"),
    (["--agents", "annealer"], "unknown agent 'annealer'"),
    (["--agents", "cmaes:popsize"], "must read key=value"),
    (["--problems", "nope"], "unknown problem 'nope'"),
    (["--problems", "lti-7"], "even number"),
    (["--threshold-fraction", "2"], "--threshold-fraction must be in (0, 1]"),
    (["--threshold-fraction", "nan"], "--threshold-fraction must be in (0, 1]"),
    (["--seeds", "0"], "must be at least 1"),
    (["--budget", "x"], "invalid int value"),
    (["--budget", str(10**15)], "of memory"),
    (["--out", "/dev/null"], "is a file"),
]


@pytest.mark.parametrize("argv, words", BENCHMARK)
def test_benchmark_command_lines_refused(argv, words, tmp_path, capsys, nothing_runs):
    base = ["--problems", "lti-4", "--agents", "monte-carlo", "--seeds", "2", "--budget", "20",
            "--out", str(tmp_path / "b")]
    assert _status(benchmark.main, base + argv) == 2
    _one_error_line(capsys, words)
    assert not (tmp_path / "b" / "runs.csv").exists()


def test_benchmark_without_the_psytaliro_extra_is_one_line(tmp_path, capsys, monkeypatch,
                                                           nothing_runs):
    import sys

    monkeypatch.setitem(sys.modules, "staliro", None)  # as if the extra were not installed
    assert benchmark.main(["--problems", "lti-4", "--agents", "psy-uniform", "--out",
                           str(tmp_path)]) == 2
    _one_error_line(capsys, "psy-uniform", "lftgym[psytaliro]")
    assert not (tmp_path / "runs.csv").exists()


TRAIN = [
    (["--algo-kwargs", '{"learning_rate": "abc"}'], "PPO cannot be made with them (AssertionError"),
    (["--algo-kwargs", '{"n_stepz": 8}'], "takes no 'n_stepz'"),
    (["--algo-kwargs", "[1]"], "--algo-kwargs must be a JSON object"),
    (["--env-kwargs", "{"], "--env-kwargs is not valid JSON"),
    (["--env", "nonexist"], "unknown problem 'nonexist'"),
    (["--seed", "-1"], "--seed must be at least 0"),
    (["--episodes", "0"], "must be at least 1"),
    (["--rollouts", "0"], "--rollouts must be at least 1"),
    (["--episodes", str(10**15)], "of memory"),
    (["--algo", "dqn"], "invalid choice"),
]


@pytest.mark.parametrize("argv, words", TRAIN)
def test_train_command_lines_refused(argv, words, tmp_path, capsys, nothing_runs):
    assert _status(train.main, ["--env", "lti-4", "--episodes", "2", *argv, "--out",
                                str(tmp_path)]) == 2
    _one_error_line(capsys, words)


def test_interrupted_benchmark_resumes_its_finished_runs(tmp_path, capsys, monkeypatch):
    argv = ["--problems", "lti-4", "--agents", "monte-carlo", "cmaes", "--scaled", "--seeds", "3",
            "--budget", "20", "--out", str(tmp_path / "b")]
    assert benchmark.main(argv[:-1] + [str(tmp_path / "straight")]) == 0
    straight = json.loads((tmp_path / "straight" / "results.json").read_text())
    capsys.readouterr()
    progress = benchmark.Progress.__call__

    def interrupt_at_the_fourth(self, key, text, wall):
        progress(self, key, text, wall)
        if self.done == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(benchmark.Progress, "__call__", interrupt_at_the_fourth)
    assert benchmark.main(argv) == 130
    out, err = capsys.readouterr()
    assert "[4/6, ETA " in out and err.strip().splitlines()[-1] == (
        f"interrupted: 4 finished runs are saved in {tmp_path / 'b' / 'runs.jsonl'}; run the same "
        "command again to continue from there")
    monkeypatch.setattr(benchmark.Progress, "__call__", progress)
    assert benchmark.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("finished before") == 4 and "[6/6] lti-4      cmaes" in out
    resumed = json.loads((tmp_path / "b" / "results.json").read_text())
    # the same runs as without the interruption (the same seeds replay the same searches)
    assert [(r["agent"], r["seed"], r["best"]) for r in resumed["problems"][0]["runs"]] == [
        (r["agent"], r["seed"], r["best"]) for r in straight["problems"][0]["runs"]]
