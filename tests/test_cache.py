"""The stage cache: keys follow settings and the content of the inputs, files are checked, writes are
atomic and a failed write says what is kept; in the study, recomputed upstream stages invalidate
what they feed and timed-out analyses are retried."""

from __future__ import annotations

import errno
import logging
import os
import shutil
import stat
import sys
import tempfile
import time
import types

import numpy as np
import pytest
from test_pipeline import TINY, two_masses

import pipeline.study.cache
from lftgym.errors import ConfigError, LftgymError
from pipeline.cfnn import CFNN
from pipeline.coverage_data import CoverageData
from pipeline.study.cache import CacheWriteError, StageCache, content_digest, stage_key
from pipeline.study.config import load_config
from pipeline.study.stages import StageError
from pipeline.study.study import Study


def test_key_depends_on_settings_and_inputs_only():
    base = stage_key("pnlss", {"degree": 3, "samples": 100}, {"trim": "abc"})
    assert base == stage_key("pnlss", {"samples": 100, "degree": 3}, {"trim": "abc"})
    assert base != stage_key("pnlss", {"degree": 4, "samples": 100}, {"trim": "abc"})
    assert base != stage_key("pnlss", {"degree": 3, "samples": 100}, {"trim": "abd"})
    assert stage_key("a", {"w": np.arange(3.0)}) != stage_key("a", {"w": np.arange(3.0) + 1})


def test_content_digest_ignores_wall_clock_entries_only():
    base = {"w": np.arange(3.0), "seconds": 1.0, "fit": {"timings": {"solve": 2.0}, "agent_seconds": 3.0}}
    same = {"w": np.arange(3.0), "seconds": 9.0, "fit": {"timings": {"solve": 0.5}, "agent_seconds": 0.1}}
    assert content_digest(base) == content_digest(same)
    assert content_digest(base) != content_digest({**base, "w": np.arange(3.0) + 1e-12})
    assert content_digest(base) != content_digest({**base, "fit": {"timings": {}, "loss": 0.0}})


def test_run_computes_once_then_loads(tmp_path):
    cache = StageCache(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"value": np.arange(4)}

    first = cache.run("stage", {"x": 1}, compute)
    second = cache.run("stage", {"x": 1}, compute)
    assert (first.from_cache, second.from_cache, len(calls)) == (False, True, 1)
    assert (first.key, first.ref, first.seconds) == (second.key, second.ref, second.seconds)
    assert np.array_equal(second.value["value"], np.arange(4))
    cache.run("stage", {"x": 2}, compute)
    assert len(calls) == 2


def test_recomputed_upstream_with_new_content_invalidates_its_dependants(tmp_path):
    cache = StageCache(tmp_path)
    up = cache.run("up", {"budget": 1}, lambda: {"weights": np.ones(3), "seconds": 0.1})
    down = cache.run("down", {}, lambda: "from ones", {"up": up.ref})
    cache.path("up", up.key).write_bytes(b"garbage")                # lost: recomputed, same key
    same = cache.run("up", {"budget": 1}, lambda: {"weights": np.ones(3), "seconds": 0.7})
    assert (same.key, same.ref, same.from_cache) == (up.key, up.ref, False)   # same content: same ref
    assert cache.run("down", {}, lambda: "not used", {"up": same.ref}).value == "from ones"
    cache.path("up", up.key).write_bytes(b"garbage")
    other = cache.run("up", {"budget": 1}, lambda: {"weights": np.zeros(3), "seconds": 0.1})
    assert other.key == up.key and other.ref != up.ref
    again = cache.run("down", {}, lambda: "from zeros", {"up": other.ref})
    assert (again.value, again.from_cache) == ("from zeros", False) and again.key != down.key


def test_corrupt_artefact_is_recomputed(tmp_path, caplog):
    cache = StageCache(tmp_path)
    key = cache.run("stage", {}, lambda: 41).key
    path = cache.path("stage", key)
    blob = bytearray(path.read_bytes())
    blob[-1] ^= 0xFF
    path.write_bytes(bytes(blob))
    with caplog.at_level("WARNING"):
        art = cache.run("stage", {}, lambda: 42)
    assert (art.value, art.from_cache) == (42, False)
    assert "corrupt" in caplog.text
    assert cache.load("stage", key).value == 42


def test_file_under_another_stage_name_or_key_is_rejected(tmp_path, caplog):
    cache = StageCache(tmp_path)
    a = cache.run("cfnn-m1", {"m": 1}, lambda: "model of m = 1")
    b_key = stage_key("cfnn-m2", {"m": 2})
    shutil.copyfile(cache.path("cfnn-m1", a.key), cache.path("cfnn-m2", b_key))      # another stage
    shutil.copyfile(cache.path("cfnn-m1", a.key), cache.path("cfnn-m1", "0" * 16))   # another key
    with caplog.at_level("WARNING", logger="lftgym.pipeline"):
        assert cache.load("cfnn-m1", "0" * 16) is None
        b = cache.run("cfnn-m2", {"m": 2}, lambda: "model of m = 2")
    assert (b.value, b.from_cache, b.key) == ("model of m = 2", False, b_key)
    assert caplog.text.count("rejected") == 2 and "holds the artefact of stage cfnn-m1" in caplog.text
    assert cache.load("cfnn-m2", b_key).value == "model of m = 2"     # the copy was replaced
    assert cache.load("cfnn-m1", a.key).value == "model of m = 1"     # the original is untouched


def test_result_that_reached_its_time_limit_is_marked(tmp_path):
    cache = StageCache(tmp_path)
    slow = cache.run("slow", {}, lambda: time.sleep(0.05), time_limit=0.01)
    quick = cache.run("quick", {}, lambda: None, time_limit=60.0)
    unlimited = cache.run("unlimited", {}, lambda: time.sleep(0.05))
    assert (slow.time_limited, quick.time_limited, unlimited.time_limited) == (True, False, False)
    assert cache.load("slow", slow.key).time_limited and slow.entry()["time_limited"]


def test_artefact_pickled_before_the_coverage_data_moved_is_read_as_the_class_it_is_now(tmp_path, monkeypatch):
    """A coverage database stored while CoverageData lived in pipeline.cases (before the runner moved to
    pipeline.study) is served from the cache with its stored digest, so the stages below it keep their keys."""
    db = CoverageData([np.ones((3, 2))], [np.arange(3)], [np.zeros((3, 1))], np.array([2.5]), 1.0, None, 3, "old")
    cache = StageCache(tmp_path)
    with monkeypatch.context() as old_layout:
        module = types.ModuleType("pipeline.cases")
        module.CoverageData = CoverageData
        old_layout.setitem(sys.modules, "pipeline.cases", module)
        old_layout.setattr(CoverageData, "__module__", "pipeline.cases")
        stored = cache.save("coverage", "k", db, seconds=1.0)
    assert b"pipeline.cases" in (tmp_path / "coverage-k.pkl").read_bytes()     # written in the old layout
    assert "pipeline.cases" not in sys.modules and CoverageData.__module__ == "pipeline.coverage_data"
    art = StageCache(tmp_path).load("coverage", "k")
    assert type(art.value) is CoverageData and art.digest == stored.digest
    assert art.value.method == "old" and art.value.spreads.tolist() == [2.5]
    np.testing.assert_array_equal(art.value.runs[0], db.runs[0])


def test_interrupted_compute_leaves_no_artefact(tmp_path):
    cache = StageCache(tmp_path)

    def boom():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cache.run("stage", {}, boom)
    assert list(tmp_path.iterdir()) == []


def test_unwritable_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="cannot write"):
        StageCache(blocker / "sub")


def make_read_only(folder, monkeypatch) -> None:
    """Remove the write bits of ``folder``; as root, where they are not enforced, refuse the
    temporary files the cache makes in such a folder with the error the kernel gives others."""
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP)
    if os.geteuid() == 0:
        real = tempfile.mkstemp

        def mkstemp(*args, dir=None, **kwargs):
            if dir is not None and not os.stat(dir).st_mode & 0o222:
                raise PermissionError(errno.EACCES, "Permission denied", str(dir))
            return real(*args, dir=dir, **kwargs)

        monkeypatch.setattr(pipeline.study.cache.tempfile, "mkstemp", mkstemp)


def test_write_failure_says_what_is_kept_and_how_to_resume(tmp_path, monkeypatch):
    cache = StageCache(tmp_path / "cache")
    first = cache.run("first", {}, lambda: 1)
    make_read_only(cache.root, monkeypatch)
    try:
        with pytest.raises(CacheWriteError) as info:
            cache.run("second", {}, lambda: 2, {"first": first.ref})
    finally:
        cache.root.chmod(0o755)
    message = str(info.value)
    assert "\n" not in message and "PermissionError" in message
    assert "stage second: cannot store" in message and "kept: the 1 stage(s) of this run stored there (first)" in message
    assert "run the same command again" in message
    assert sorted(p.name for p in cache.root.iterdir()) == [cache.path("first", first.key).name]


# ---------------------------------------------------------------------------- in the study

@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A tiny study run once: its configuration, output folder and results."""
    out = tmp_path_factory.mktemp("cached")
    config = load_config(quick=True, overrides=TINY)
    return config, out, Study(config, out, small=two_masses()).run()


def fake_study(gamma: float) -> type[Study]:
    """A Study whose analyses give ``gamma`` (the class goes to the analysis' child process by value)."""
    class FakeStudy(Study):
        def _iqc(self, case, model, bounds, beta):
            return {"gamma": gamma, "verified": True, "status": "optimal", "message": "", "lmi_dim": 3,
                    "seconds": 0.0, "beta": beta, "delta_size": model["lft"].size, "n_states": model["lft"].nx}
    return FakeStudy


class StuckStudy(Study):
    """A Study whose analyses never return within the limit."""

    def _iqc(self, case, model, bounds, beta):
        time.sleep(600)


def test_retrained_cfnn_invalidates_the_stages_it_feeds(stored, tmp_path, monkeypatch):
    config, out, results = stored
    copy = tmp_path / "retrained"
    shutil.copytree(out, copy)
    old = results["stages"]["cfnn-m1"]
    (copy / "cache" / f"cfnn-m1-{old['key']}.pkl").write_bytes(b"lost")
    fit = CFNN.fit

    def other_fit(self, *args, **kwargs):        # a retraining that ends elsewhere (as a time limit can)
        self.seed += 1
        return fit(self, *args, **kwargs)

    monkeypatch.setattr(CFNN, "fit", other_fit)
    again = fake_study(7.0)(config, copy, small=two_masses()).run()
    st = again["stages"]
    assert st["cfnn-m1"]["key"] == old["key"] and st["cfnn-m1"]["ref"] != old["ref"]
    assert again["cfnn"][0]["train_loss"] != results["cfnn"][0]["train_loss"]     # another model
    below = ["error-m1", "iqc-m1-nominal", "iqc-m1-eom", "iqc-m1-iqc", "frozen-m1", "iqc-m1-nominal-box0.5",
             "frozen-m1-box0.5"]
    assert not any(st[name]["from_cache"] for name in below)
    assert all(st[name]["key"] != results["stages"][name]["key"] for name in below)
    assert again["iqc"]["1-nominal"]["gamma"] == 7.0 != results["iqc"]["1-nominal"]["gamma"]
    others = [name for name in st if name not in below and name != "cfnn-m1"]
    assert others and all(st[name]["from_cache"] for name in others)   # m = 0 and m = l read nothing new
    assert again["iqc"]["2-iqc"] == results["iqc"]["2-iqc"]


def test_training_that_reached_its_time_limit_is_marked(stored, tmp_path, monkeypatch):
    _, out, _ = stored
    copy = tmp_path / "cut"
    shutil.copytree(out, copy)
    cut = load_config(quick=True, overrides={**TINY, "cfnn": {**TINY["cfnn"], "max_seconds": 1e-3}})
    st = fake_study(7.0)(cut, copy, small=two_masses()).run()["stages"]
    assert st["cfnn-m1"]["time_limited"] and not st["cfnn-m1"]["from_cache"]
    assert not any(s["time_limited"] for name, s in st.items() if name != "cfnn-m1")
    assert fake_study(7.0)(cut, copy, small=two_masses()).run()["stages"]["cfnn-m1"]["time_limited"]   # read back


def test_copied_artefact_is_rejected_in_the_study(stored, tmp_path, caplog):
    config, out, results = stored
    copy = tmp_path / "copied"
    shutil.copytree(out, copy)
    st = results["stages"]
    cache = copy / "cache"
    shutil.copyfile(cache / f"error-m0-{st['error-m0']['key']}.pkl", cache / f"error-m1-{st['error-m1']['key']}.pkl")
    with caplog.at_level(logging.WARNING, logger="lftgym.pipeline"):
        again = Study(config, copy, small=two_masses()).run()
    assert "error-m1" in caplog.text and "rejected" in caplog.text
    assert not again["stages"]["error-m1"]["from_cache"]
    bound = [r["error_gain"][m]["iqc"]["agent_bound"] for r, m in ((again, 1), (results, 1), (results, 0))]
    assert bound[0] == bound[1] != bound[2]                   # m = 1's own bound, not the copied m = 0 one
    assert again["stages"]["error-m1"]["ref"] == st["error-m1"]["ref"]
    assert again["stages"]["iqc-m1-iqc"]["from_cache"]        # the same result again: nothing below moves


def test_timed_out_analysis_is_retried_on_the_next_run(stored, tmp_path, monkeypatch):
    _, out, _ = stored
    copy = tmp_path / "timeouts"
    shutil.copytree(out, copy)
    iqc = {**TINY["iqc"], "timeout_s": 0.5, "grid": 10}        # grid: keys of their own
    slow = load_config(quick=True, overrides={**TINY, "iqc": iqc})
    first = StuckStudy(slow, copy, small=two_masses()).run()
    assert all(entry["status"] == "timeout" for entry in first["iqc"].values())
    assert all(first["stages"][f"iqc-m{job}"]["time_limited"] for job in first["iqc"])

    five = fake_study(5.0)
    keep = load_config(quick=True, overrides={**TINY, "iqc": {**iqc, "retry_timeouts": False}})
    kept = five(keep, copy, small=two_masses()).run()
    assert all(entry["status"] == "timeout" for entry in kept["iqc"].values())
    assert all(kept["stages"][f"iqc-m{job}"]["from_cache"] for job in kept["iqc"])

    patient = load_config(quick=True, overrides={**TINY, "iqc": {**iqc, "timeout_s": 120.0}})   # a child starts
    retried = five(patient, copy, small=two_masses()).run()                                    # in about 2 s
    for job, entry in retried["iqc"].items():
        assert (entry["status"], entry["gamma"]) == ("optimal", 5.0)
        assert not retried["stages"][f"iqc-m{job}"]["from_cache"]
        assert not retried["stages"][f"iqc-m{job}"]["time_limited"]
        assert retried["stages"][f"iqc-m{job}"]["key"] == first["stages"][f"iqc-m{job}"]["key"]


def test_unwritable_cache_mid_run_keeps_the_stages_and_names_the_lost_result(stored, tmp_path, monkeypatch):
    _, out, _ = stored
    copy = tmp_path / "read-only"
    shutil.copytree(out, copy)
    three = fake_study(3.0)
    changed = load_config(quick=True, overrides={**TINY, "iqc": {**TINY["iqc"], "grid": 11}})
    study = three(changed, copy, small=two_masses())
    make_read_only(study.cache.root, monkeypatch)
    try:
        with pytest.raises(StageError) as info:
            study.run()
    finally:
        study.cache.root.chmod(0o755)
    message = str(info.value)
    assert isinstance(info.value, LftgymError) and "\n" not in message     # the CLI prints it on one line
    assert "PermissionError" in message and "run the same command again" in message
    assert "error-m2" in message.split("kept:")[1]                          # the stages read are kept
    assert "not stored: status optimal, gamma = 3.0" in message
    resumed = three(changed, copy, small=two_masses()).run()
    assert all(s["from_cache"] for name, s in resumed["stages"].items() if not name.startswith("iqc-"))
    assert all(entry["gamma"] == 3.0 for entry in resumed["iqc"].values())
