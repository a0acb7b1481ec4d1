"""The IQC stage's schedule (pipeline.study.stages.Stages.run_analyses) on stand-in jobs: largest Delta
first, a job with Delta_E after the one without, the implied infeasibility, progress lines, the cache."""

from __future__ import annotations

import logging
import os
import re

import pytest

from pipeline.study.cache import StageCache
from pipeline.study.stages import Analysis, StageError, Stages


def _job(name: str, size: int, status: str = "verified", *, rank: int = 0, after: str | None = None,
         marker=None) -> Analysis:
    def compute():
        if marker is not None:             # the order the children started in, across processes
            with open(marker, "a") as f:
                f.write(name + "\n")
        return {"gamma": float(size), "verified": status == "verified", "status": status, "lmi_dim": 1}
    return Analysis(name, {"size": size}, {}, compute, size, rank=rank, after=after)


def test_largest_first_after_waits_and_infeasible_is_implied(tmp_path, caplog):
    marker = tmp_path / "order.txt"
    jobs = [_job("small", 1, marker=marker), _job("small-eom", 1, after="small", rank=1, marker=marker),
            _job("big-frozen", 9, rank=2, marker=marker), _job("big", 9, "infeasible", marker=marker),
            _job("big-eom", 9, after="big", rank=1, marker=marker)]
    stages = Stages(StageCache(tmp_path / "cache"))
    with caplog.at_level(logging.INFO, logger="lftgym.pipeline"):
        done = stages.run_analyses(jobs, workers=1, timeout_s=None, retry_timeouts=True)
    assert list(done) == [j.name for j in jobs]
    # one worker: the largest Delta first, by rank within a size; an "after" job once its job ended
    assert marker.read_text().split() == ["big", "big-frozen", "small", "small-eom"]
    assert done["big-eom"]["status"] == "infeasible" and "implied by big" in done["big-eom"]["message"]
    assert "big-eom" not in stages.entries                  # not run, not stored
    assert done["small-eom"]["gamma"] == 1.0 and stages.entries["small-eom"]["from_cache"] is False
    progress = [r.getMessage() for r in caplog.records if r.getMessage().startswith("IQC stage:")]
    assert re.fullmatch(r"IQC stage: 1 of 5 done after \d+\.\d s; running: none", progress[0])
    assert re.fullmatch(r"IQC stage: 5 of 5 done after \d+\.\d s; running: none", progress[-2])
    assert re.fullmatch(r"IQC stage: 5 jobs \(4 computed\) in \d+\.\d s of wall time, 1 at a time", progress[-1])
    os.remove(marker)
    again = Stages(StageCache(tmp_path / "cache")).run_analyses(jobs, workers=2, timeout_s=None, retry_timeouts=True)
    assert again == done and not marker.exists()           # every job read back (or implied) from the cache


def test_a_job_waiting_for_an_unknown_one_is_refused(tmp_path):
    with pytest.raises(StageError, match="wait for \\['nowhere'\\]"):
        Stages(StageCache(tmp_path)).run_analyses([_job("a", 1, after="nowhere")], workers=1, timeout_s=None,
                                                  retry_timeouts=True)
