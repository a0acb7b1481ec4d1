"""pipeline.error_gain: each search says how it ended (the report's Table II column and finding (ii))."""

from __future__ import annotations

import pytest

from agents.problems import problem
from lftgym.envs import exact_gain
from pipeline.error_gain import error_bounds, falsify


def test_power_converges_on_an_lti_pair_and_monte_carlo_has_no_rule():
    env = problem("lti-8").make()
    run = falsify(env, "power", 400, 0)
    # the power iteration's rule held well inside 400 simulations, at the exact gain
    assert run["converged"] is True and run["stop"] == "converged" and run["n_simulations"] < 400
    assert run["best"] == pytest.approx(exact_gain(env)[0], rel=1e-3)
    short = falsify(problem("lti-8").make(), "power", 12, 0)
    assert short["converged"] is False and short["stop"] == "budget" and short["n_simulations"] <= 12
    out = error_bounds(lambda kind: problem("lti-8").make(), pairs=["iqc"], available=["iqc"], agent="power",
                       budget=12, seed=0, monte_carlo=True, seed_model=None, dt=0.1)["iqc"]
    assert out["agent_converged"] is False and out["agent_stop"] == "budget"
    assert out["mc_converged"] is None and out["mc_stop"] == "budget" and out["mc_simulations"] == 12
