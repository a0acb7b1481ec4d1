"""The stage cache: keys follow settings and inputs, writes are atomic, corrupt files recompute."""

from __future__ import annotations

import numpy as np
import pytest

from lftgym.errors import ConfigError
from pipeline.cache import StageCache, stage_key


def test_key_depends_on_settings_and_inputs_only():
    base = stage_key("pnlss", {"degree": 3, "samples": 100}, {"trim": "abc"})
    assert base == stage_key("pnlss", {"samples": 100, "degree": 3}, {"trim": "abc"})
    assert base != stage_key("pnlss", {"degree": 4, "samples": 100}, {"trim": "abc"})
    assert base != stage_key("pnlss", {"degree": 3, "samples": 100}, {"trim": "abd"})
    assert stage_key("a", {"w": np.arange(3.0)}) != stage_key("a", {"w": np.arange(3.0) + 1})


def test_run_computes_once_then_loads(tmp_path):
    cache = StageCache(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"value": np.arange(4)}

    first, key, hit1 = cache.run("stage", {"x": 1}, compute)
    second, key2, hit2 = cache.run("stage", {"x": 1}, compute)
    assert (hit1, hit2, len(calls), key) == (False, True, 1, key2)
    assert np.array_equal(second["value"], np.arange(4))
    cache.run("stage", {"x": 2}, compute)
    assert len(calls) == 2


def test_corrupt_artefact_is_recomputed(tmp_path, caplog):
    cache = StageCache(tmp_path)
    _, key, _ = cache.run("stage", {}, lambda: 41)
    path = cache.path("stage", key)
    blob = bytearray(path.read_bytes())
    blob[-1] ^= 0xFF
    path.write_bytes(bytes(blob))
    with caplog.at_level("WARNING"):
        value, _, hit = cache.run("stage", {}, lambda: 42)
    assert (value, hit) == (42, False)
    assert "corrupt" in caplog.text
    assert cache.load("stage", key) == (True, 42)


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
