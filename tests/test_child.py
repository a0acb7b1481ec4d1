"""The study's child processes (pipeline.study.child): results, failures, time limits, BLAS threads."""

from __future__ import annotations

import time

import numpy as np  # noqa: F401  (loads OpenBLAS, whose threads the children limit)
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from pipeline.study.child import Children


def _blas_threads() -> int:
    """The most threads of any loaded BLAS (some wheels bring a single-threaded OpenBLAS too)."""
    return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")


def _run(*jobs, workers: int = 2, time_limit: float | None = None) -> dict:
    out = {}
    with Children(workers, time_limit) as children:
        pending = list(jobs)
        while pending or children:
            while pending and children.free():
                tag, fn = pending.pop(0)
                children.start(tag, fn)
            for tag, result, _ in children.ended():
                out[tag] = result
    return out


def test_children_return_results_failures_and_stop_at_the_time_limit():
    out = _run(("ok", lambda: 41 + 1), ("bad", lambda: 1 / 0), ("slow", lambda: time.sleep(30)),
               workers=2, time_limit=2.0)
    assert out["ok"] == ("ok", 42)
    assert out["bad"][0] == "error" and out["bad"][1].startswith("ZeroDivisionError")
    assert out["slow"] is None                               # stopped at the limit


def test_children_use_one_blas_thread_unless_the_user_chose(monkeypatch):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with threadpool_limits(limits=2, user_api="blas"):
        assert _blas_threads() == 2
        assert _run(("child", _blas_threads))["child"] == ("ok", 1)
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")     # the user's choice is kept
        assert _run(("child", _blas_threads))["child"] == ("ok", 2)
        assert _blas_threads() == 2                          # the parent is not changed


def _log_and_return() -> int:
    import logging
    logging.getLogger("lftgym.pipeline").info("child says %d", 7)
    return 3


def test_a_childs_log_lines_reach_the_parents_handlers(caplog):
    import logging
    with caplog.at_level(logging.INFO, logger="lftgym.pipeline"):
        assert _run(("log", _log_and_return))["log"] == ("ok", 3)
    assert [r.getMessage() for r in caplog.records if r.name == "lftgym.pipeline"] == ["child says 7"]


def test_a_child_starts_fresh_so_a_parent_that_ran_jax_does_not_deadlock_it():
    jax = pytest.importorskip("jax")
    jax.numpy.ones(3).sum().block_until_ready()              # the parent's XLA threads are running

    def child_jax() -> float:
        import jax.numpy as jnp
        return float(jnp.arange(4.0).sum())

    assert _run(("jax", child_jax), time_limit=120.0)["jax"] == ("ok", 6.0)
