"""The Delta_E bound by falsification (the paper's eq. (14)) and the lower end of the sandwich.

For each error pair (``"iqc"``: the model loop is what the IQC analysis sees; ``"eom"``: the loops
differ only in the EOM) an agent searches the ErrorGain env for the largest ``||delta y|| / ||d||``,
started from the worst case of a linear model where one is given (model seeding), and Monte Carlo
searches it at the same budget; the larger of the two is the bound. A run whose model scheduling
leaves the SLTV bounds given to the IQC counts only up to there, as one that leaves the envelope.
The same search on the nonlinear system's own gain gives the falsified lower bound of the sandwich.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np

import agents
from lftgym.envs import ErrorGain

log = logging.getLogger("lftgym.pipeline")

#: why a falsification run was cut short (``info["invalid"]``)
INVALID_REASONS = ("left_envelope", "scheduling", "diverged")


def falsify(env: ErrorGain, name: str, budget: int, seed: int, model=None) -> dict:
    """One falsification run: best (over valid prefixes), curve, the runs cut short by reason, and
    how it stopped (``converged``: the agent's stopping rule held, False: it stopped on its budget,
    None: an agent without a rule, e.g. Monte Carlo; ``stop``: "converged" or "budget").

    With a linear ``model`` of the env's map, the agent starts from the model's worst case
    (``agents.make("seeded", agent=name, model=model)``)."""
    start = time.perf_counter()
    agent = agents.make(name) if model is None else agents.make("seeded", agent=name, model=model)
    result = agent.run(env, budget, seed=seed)
    reasons = [e.info.get("invalid") for e in result.evaluations if e.info.get("kind") != "adjoint"]
    invalid = {r: sum(x == r for x in reasons) for r in INVALID_REASONS}
    return {"best": result.best_objective, "curve": result.curve.tolist(), "n_simulations": result.n_simulations,
            "seconds": time.perf_counter() - start, "best_params": result.best_params.tolist(),
            "invalid": {"total": sum(invalid.values()), **invalid},
            "converged": result.extras.get("converged"), "stop": result.extras.get("stop", "budget")}


def stop_text(converged: bool | None) -> str:
    """How a search ended, in words: "converged", "stopped on its budget" (its rule did not hold),
    or "its budget" for an agent without a stopping rule (Monte Carlo)."""
    if converged is None:
        return "its budget (no stopping rule)"
    return "converged" if converged else "stopped on its budget"


def scheduling_limits(bounds: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lower, upper)`` of the model's scheduling from its SLTV descriptions (None without any)."""
    if not bounds:
        return None
    return (np.array([b["range"][0] for b in bounds.values()]),
            np.array([b["range"][1] for b in bounds.values()]))


def error_bounds(make_env: Callable[[str], ErrorGain], *, pairs: Sequence[str], available: Sequence[str],
                 agent: str, budget: int, seed: int, monte_carlo: bool, seed_model, dt: float) -> dict:
    """The Delta_E bound of each error pair in ``pairs``: the agent's and Monte Carlo's (eq. (14)).

    Parameters
    ----------
    make_env : callable
        ``kind -> ErrorGain`` env of that error pair.
    pairs : sequence of str
        The pairs asked for ("iqc" and / or "eom"); "iqc" is searched first.
    available : sequence of str
        The pairs the system has: one asked for but not among them repeats the first of them
        (``"same_as"``; the small systems have one pair).
    agent, budget, seed : str, int, int
        The falsifier, its simulations per search (Monte Carlo's too) and seed.
    monte_carlo : bool
        Also search with Monte Carlo.
    seed_model : linear model or None
        Start the agent from this model's worst case (model seeding); None: unseeded.
    dt : float
        Sample time (for the recorded horizon in seconds).
    """
    out: dict[str, dict] = {}
    for kind in [k for k in ("iqc", "eom") if k in pairs]:          # iqc first: eom may repeat it
        if kind not in available:
            out[kind] = {**out[available[0]], "same_as": available[0]}
            continue
        env = make_env(kind)
        entry = {"agent": agent, "model_seed": seed_model is not None, "budget": budget,
                 "horizon_s": env.horizon * dt}
        for prefix, name in (("agent", agent), ("mc", "monte-carlo" if monte_carlo else None)):
            if name is None:
                continue
            run = falsify(env, name, budget, seed, seed_model if prefix == "agent" else None)
            entry.update({f"{prefix}_bound": run["best"], f"{prefix}_curve": run["curve"],
                          f"{prefix}_seconds": run["seconds"], f"{prefix}_simulations": run["n_simulations"],
                          f"{prefix}_invalid": run["invalid"], f"{prefix}_converged": run["converged"],
                          f"{prefix}_stop": run["stop"]})
            log.info("error pair %s, %s: bound %.4g in %d simulations, %s (%d runs cut short at the edge of H "
                     "or of the scheduling bounds)", kind, name, run["best"], run["n_simulations"],
                     stop_text(run["converged"]), run["invalid"]["total"])
        out[kind] = entry
    return out


def sandwich_gain(env: ErrorGain, *, agent: str, budget: int, seed: int, seed_model, dt: float) -> dict:
    """The falsified lower bound of the nonlinear system's own gain from d to its output (``env``:
    the system against the zero model), by ``agent`` (model-seeded with ``seed_model``)."""
    res = falsify(env, agent, budget, seed, seed_model)
    return {"gain": res["best"], "curve": res["curve"], "seconds": res["seconds"], "agent": agent,
            "model_seed": seed_model is not None,
            "n_simulations": res["n_simulations"], "invalid": res["invalid"],
            "converged": res["converged"], "stop": res["stop"],
            "horizon_s": env.horizon * dt}
