"""The falsifier benchmark: problems x agents x seeds at a simulation budget (``python -m agents.benchmark``).

For every problem (:mod:`agents.problems`) and agent, each seed is one run at ``--budget``
simulations (agents listed in ``--scaled`` also run at ``--scale`` times the budget, e.g. Monte
Carlo x10). Metrics, against the best known value (the exact answer where one exists, else the
best value any run found):

- the best objective after each simulation (curves: median and range over seeds, PNG);
- the fraction of the best known value reached (median and worst seed);
- simulations to reach 95%, 99% and 99.9% of it (median over seeds; "never" if most seeds do not);
- the falsification rate: seeds whose best reaches ``--threshold-fraction`` of the best known value;
- wall time per run.

The structure-exploiting agents (``power``, ``gradient``, ``seeded``; rows skipped on problems
whose env has no adjoint or no seeding model) are charged in the same unit: an adjoint counts as
the pair's ``gradient_cost - 1`` simulations (``benchmarks/bench_gradients.py`` measures it), so
their curves against simulations compare with the black-box agents'.

On a shared machine run it with ``OPENBLAS_NUM_THREADS=1``: multi-threaded BLAS on busy cores
slows the small linear algebra of CMA-ES (e.g. a 140 x 140 ``eigh``) by up to ~100x.

Every problem name and agent spec is checked before the first run, and each agent's runs (their
memory) before a problem's first. Each run is printed as it ends, with its place among all the
runs and an ETA, and kept in ``runs.jsonl`` at once: the same command run again (after Ctrl-C,
say) skips the (problem, agent, seed) runs found there. Writes ``runs.csv`` (one row per run),
``summary.csv``, ``table.md``, ``results.json`` (with the curves and best parameters) and
``curves-<problem>.png`` to ``--out`` after each problem, and prints the table.
Examples::

    python -m agents.benchmark --quick
    python -m agents.benchmark --problems lti-20 --agents cmaes monte-carlo --seeds 10 --budget 400
    python -m agents.benchmark --problems lti-20 lti-24 lti-40 --agents power gradient \
        seeded:agent=cmaes cmaes --seeds 10 --budget 50
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

from agents import make, parse_spec
from agents._cli import ArgumentParser, run_cli
from agents.benchmark_runs import Progress, RunStore, run_key
from agents.problems import PROBLEMS, problem
from lftgym._cli import run_command, writable_folder
from lftgym.errors import ConfigError

DEFAULT_AGENTS = ("monte-carlo", "quasi-random", "cmaes", "staliro-sa", "staliro-ce", "ppo", "sac",
                  "psy-uniform", "psy-annealing", "power", "gradient", "seeded:agent=cmaes")
STALIRO = ("staliro-sa", "staliro-ce")
#: agents that need the env's exact gradients (lftgym.envs.gradients); rows skipped elsewhere
GRADIENT_AGENTS = ("power", "gradient", "policy+power", "policy+gradient")
#: saved policies (``path=DIR``), run where the env gives the observations they were trained on
POLICY_AGENTS = ("policy", "policy+power", "policy+gradient", "policy+cmaes")


def agent_unsupported(prob, env, agent_name: str, settings: dict) -> str | None:
    """Why the agent cannot run on this problem (no adjoint, no seeding model, a policy trained
    on other observations), or None."""
    from lftgym.envs.gradients import check_gradients

    inner = settings.get("agent", "cmaes") if agent_name == "seeded" else agent_name
    if agent_name == "seeded" and "model" not in settings and prob.seed_model is None:
        return "the problem has no seeding model"
    if agent_name in POLICY_AGENTS:
        try:
            make(agent_name, **settings).observed(env)
        except ConfigError as exc:
            return str(exc)
    if inner in GRADIENT_AGENTS:
        try:
            check_gradients(env)
        except ConfigError as exc:
            return str(exc)
    return None


#: ``"name"`` or ``"name:key=value,key=value"`` (values as Python literals) -> (name, settings)
parse_agent = parse_spec


def sims_to(curve: np.ndarray, level: float) -> int | None:
    """Simulations (1-based) until the curve first reaches ``level``, None if it never does."""
    hit = np.flatnonzero(curve >= level)
    return int(hit[0]) + 1 if hit.size else None


def _median_sims(values: list[int | None]) -> str:
    med = np.median([np.inf if v is None else v for v in values])
    return "never" if not np.isfinite(med) else f"{med:.0f}"


def agent_plan(specs: list[str], budget: int, scaled: set[str], scale: int) -> list[tuple]:
    """``(spec, name, settings, [(budget, label), ...])`` for each agent spec."""
    plan = []
    for spec in specs:
        name, settings = parse_agent(spec)
        budgets = [(budget, spec)] + ([(budget * scale, f"{spec} x{scale}")]
                                      if name in scaled and scale > 1 else [])
        plan.append((spec, name, settings, budgets))
    return plan


def _agent(name: str, settings: dict, exact: float | None, threshold_fraction: float):
    """The agent of a run (S-TaLiRo agents get the property ``objective < threshold``)."""
    kwargs = dict(settings)
    if name in STALIRO and "spec" not in kwargs and "threshold" not in kwargs:
        # the property 'objective < threshold'; the benchmark scores falsification itself
        kwargs["threshold"] = threshold_fraction * exact if exact is not None else 0.0
        kwargs.setdefault("stop_on_falsification", False)
    return make(name, **kwargs)


def run_problem(prob, env, plan: list[tuple], seeds: list[int], threshold_fraction: float,
                progress: Progress, finished: dict[str, dict], record, log=print) -> dict:
    """Run every agent and seed on one problem (a :class:`~agents.problems.Problem` and its env).

    ``finished`` maps :func:`run_key` to the runs of an earlier command (reused, not run again);
    ``record(key, run)`` keeps each new run as soon as it ends. Every agent's run is checked
    (:meth:`~agents.base.Agent.check_run`) before the first one starts.
    """
    from agents.base import env_dims

    name = prob.name
    exact = prob.exact_gain(env)
    param_dim = env_dims(env)[0]
    runs, todo = [], []
    for spec, agent_name, settings, budgets in plan:
        why = agent_unsupported(prob, env, agent_name, settings)
        if why is not None:
            log(f"  {name:10s} skipping {spec}: {why}")
            for _, label in budgets:
                progress.skip((name, label))
            continue
        if agent_name == "seeded" and "model" not in settings:
            settings = {**settings, "model": prob.seed_model()}
        for b, label in budgets:
            _agent(agent_name, settings, exact, threshold_fraction).check_run(param_dim, b)
            todo += [(agent_name, settings, b, label, seed) for seed in seeds]
    for agent_name, settings, b, label, seed in todo:
        key = run_key(name, label, seed, b, threshold_fraction)
        if key in finished:
            run, wall = finished[key], None
        else:
            start = time.perf_counter()
            result = _agent(agent_name, settings, exact, threshold_fraction).run(env, b, seed=seed)
            wall = time.perf_counter() - start
            run = {"problem": name, "agent": label, "seed": seed, "budget": b,
                   "n_simulations": result.n_simulations,
                   "n_training": result.n_training_simulations, "best": result.best_objective,
                   "wall_s": wall, "best_params": result.best_params.tolist(),
                   "curve": result.curve.tolist()}
            record(key, run)
        runs.append(run)
        progress((name, label), f"{name:10s} {label:22s} seed {seed}: best {run['best']:.6g} ({run['n_simulations']} "
                 f"sims, {run['wall_s']:.1f} s)" + ("" if wall is not None else ", finished before"),
                 wall)
    best_known = exact if exact is not None else max((r["best"] for r in runs), default=None)
    return {"problem": name, "description": prob.description, "exact": exact,
            "best_known": best_known,
            "threshold": None if best_known is None else threshold_fraction * best_known,
            "runs": runs}


def _runs_by_label(block: dict) -> dict[str, list[dict]]:
    """The runs of a problem block grouped by agent label, labels in first-run order."""
    groups: dict[str, list[dict]] = {}
    for r in block["runs"]:
        groups.setdefault(r["agent"], []).append(r)
    return groups


def summarise(block: dict) -> list[dict]:
    """One summary row per agent label of a problem block (none for a block without runs)."""
    known, thr = block["best_known"], block["threshold"]
    rows = []
    for label, runs in _runs_by_label(block).items():
        frac = np.array([r["best"] / known for r in runs])
        curves = [np.asarray(r["curve"]) for r in runs]
        rows.append({
            "problem": block["problem"], "agent": label, "budget": runs[0]["budget"],
            "seeds": len(runs), "exact": block["exact"],
            "median_fraction": float(np.median(frac)), "worst_fraction": float(frac.min()),
            "best_fraction": float(frac.max()),
            "sims_to_95": _median_sims([sims_to(c, 0.95 * known) for c in curves]),
            "sims_to_99": _median_sims([sims_to(c, 0.99 * known) for c in curves]),
            "sims_to_999": _median_sims([sims_to(c, 0.999 * known) for c in curves]),
            "falsification_rate": float(np.mean([c[-1] >= thr for c in curves])),
            "median_wall_s": float(np.median([r["wall_s"] for r in runs])),
            "training_sims": int(np.median([r["n_training"] for r in runs])),
        })
    return rows


def markdown(rows: list[dict], blocks: list[dict]) -> str:
    """The summary as a Markdown table per problem."""
    out = []
    for block in blocks:
        ref = (f"exact gain {block['exact']:.6g}" if block["exact"] is not None
               else f"best found {block['best_known']:.6g} (no exact answer: the best value any "
                    "agent found in this run)")
        out += [f"### {block['problem']}: {block['description']}", "",
                f"Reference: {ref}; falsification threshold {block['threshold']:.6g}.", "",
                "| agent | budget | seeds | median best/ref | worst | sims to 95% | sims to 99% "
                "| sims to 99.9% | falsified | median wall (s) | training sims |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r["problem"] == block["problem"]):
            out.append(f"| {r['agent']} | {r['budget']} | {r['seeds']} | {r['median_fraction']:.4f} "
                       f"| {r['worst_fraction']:.4f} | {r['sims_to_95']} | {r['sims_to_99']} "
                       f"| {r['sims_to_999']} "
                       f"| {r['falsification_rate']:.0%} | {r['median_wall_s']:.2f} "
                       f"| {r['training_sims']} |")
        out.append("")
    return "\n".join(out)


def plot_curves(block: dict, path: Path) -> None:
    """Median (line) and range (band) over seeds of best/ref against simulations, log x-axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.get_cmap("tab20").colors
    for i, (label, runs) in enumerate(_runs_by_label(block).items()):
        n = runs[0]["budget"]
        c = np.array([np.pad(r["curve"], (0, n - len(r["curve"])), mode="edge") for r in runs])
        c = c / block["best_known"]
        x = np.arange(1, n + 1)
        colour = colours[(2 * i) % 20 + (2 * i) // 20 % 2]
        ax.plot(x, np.median(c, axis=0), label=label, color=colour)
        ax.fill_between(x, c.min(axis=0), c.max(axis=0), color=colour, alpha=0.12)
    ax.axhline(0.99, color="k", lw=0.6, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("simulations")
    ax.set_ylabel("best objective / " + ("exact" if block["exact"] is not None else "best found"))
    ax.set_title(block["problem"])
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(blocks: list[dict], out: Path) -> str:
    """Write runs.csv, summary.csv, table.md, results.json and the PNGs; return the table."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [row for b in blocks for row in summarise(b)]
    run_rows = [{k: v for k, v in r.items() if k not in ("curve", "best_params")}
                for b in blocks for r in b["runs"]]
    for path, data in (("runs.csv", run_rows), ("summary.csv", rows)):
        with open(out / path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(data[0]))
            writer.writeheader()
            writer.writerows(data)
    table = markdown(rows, blocks)
    (out / "table.md").write_text(table)
    (out / "results.json").write_text(json.dumps({"problems": blocks, "summary": rows}))
    for b in blocks:
        plot_curves(b, out / f"curves-{b['problem']}.png")
    return table


def available_agents(specs: list[str], log=print, *, explicit: bool = False) -> list[str]:
    """The agent specs whose optional dependencies are installed; the others are skipped with a
    message, or, for agents the user named (``explicit``), refused.

    Raises
    ------
    ConfigError
        For an ``explicit`` spec whose dependency is missing, or a spec that cannot be made.
    """
    keep = []
    for spec in specs:
        name, settings = parse_agent(spec)
        if name.startswith("psy-"):
            from agents.psytaliro import _import_staliro

            try:
                _import_staliro()
            except ConfigError as exc:
                if explicit:
                    raise ConfigError(f"--agents {spec}: {exc}") from None
                log(f"skipping {spec}: PSY-TaLiRo is not installed (pip install 'lftgym[psytaliro]')")
                continue
        if name in STALIRO and "spec" not in settings:
            settings.setdefault("threshold", 0.0)  # the benchmark sets it per problem
        make(name, **settings)  # a setting it refuses ends the command before any run
        keep.append(spec)
    return keep


def parse_args(argv=None) -> argparse.Namespace:
    parser = ArgumentParser(prog="python -m agents.benchmark", description=__doc__.split("\n")[0])
    parser.add_argument("--problems", nargs="+", default=None,
                        help=f"problems (default: all of {', '.join(PROBLEMS)}; lti-P for any even P)")
    parser.add_argument("--agents", nargs="+", default=None,
                        help="agent specs name[:key=value,...] (default: all, PSY-TaLiRo if installed)")
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1 (default 10)")
    parser.add_argument("--budget", type=int, default=400, help="simulations per run (default 400)")
    parser.add_argument("--scale", type=int, default=10, help="budget multiplier of --scaled agents")
    parser.add_argument("--scaled", nargs="*", default=["monte-carlo"],
                        help="agents also run at --scale times the budget (default monte-carlo)")
    parser.add_argument("--threshold-fraction", type=float, default=0.99,
                        help="falsified = best >= this fraction of the best known value")
    parser.add_argument("--out", default="runs/benchmark", help="output folder")
    parser.add_argument("--quick", action="store_true",
                        help="a fast smoke run: lti-8, 3 seeds, budget 60, no SAC or PSY-TaLiRo")
    args = parser.parse_args(argv)
    if args.quick:
        args.problems = args.problems or ["lti-8"]
        args.agents = args.agents or ["monte-carlo", "quasi-random", "cmaes", "staliro-sa",
                                      "staliro-ce", "ppo"]
        args.seeds, args.budget = min(args.seeds, 3), min(args.budget, 60)
    if args.seeds < 1 or args.budget < 1 or args.scale < 1:
        parser.error("--seeds, --budget and --scale must be at least 1")
    if not 0 < args.threshold_fraction <= 1:
        parser.error(f"--threshold-fraction must be in (0, 1], got {args.threshold_fraction}")
    return args


def main(argv=None) -> int:
    """Run the benchmark (see the module docstring); returns the exit status.

    Every problem name and agent spec is checked before the first run (one ``error:`` line,
    exit status 2), and each agent's runs before the problem's first; each finished run goes to
    ``runs.jsonl`` at once, and the same command run again (after Ctrl-C, say) skips the runs
    found there; the other outputs are rewritten after each problem.
    """
    args = parse_args(argv)
    store = RunStore(Path(args.out))

    def saved() -> str:
        n = len(store.load())
        return (f"{n} finished runs are saved in {store.path}; run the same command again to "
                "continue from there" if n else f"nothing was saved in {args.out}/")

    return run_command(lambda: _benchmark(args, store), interrupted=saved)


def _benchmark(args: argparse.Namespace, store: RunStore) -> int:
    out = writable_folder(args.out)
    names = list(args.problems or PROBLEMS)
    problems = [problem(name) for name in names]  # an unknown name ends it here
    specs = available_agents(list(args.agents or DEFAULT_AGENTS), explicit=args.agents is not None)
    if not specs:
        raise ConfigError("none of the agents can run here; name some with --agents")
    import torch

    torch.set_num_threads(1)
    plan = agent_plan(specs, args.budget, set(args.scaled), args.scale)
    seeds = list(range(args.seeds))
    progress = Progress([(prob.name, label) for prob in problems for *_, budgets in plan
                         for _, label in budgets for _ in seeds])
    finished = store.load()
    if finished:
        print(f"resuming: the runs already in {store.path} are not run again (delete it to run "
              "them anew)")
    blocks, table = [], ""
    for prob in problems:
        try:
            env = prob.make()
        except (ImportError, AttributeError) as exc:
            print(f"skipping problem {prob.name}: {exc}")
            for *_, budgets in plan:
                for _, label in budgets:
                    progress.skip((prob.name, label))
            continue
        print(f"problem {prob.name}")
        block = run_problem(prob, env, plan, seeds, args.threshold_fraction, progress, finished,
                            store.record)
        if block["runs"]:
            blocks.append(block)
            table = write_outputs(blocks, out)  # after each problem: partial runs keep results
    if not blocks:
        raise ConfigError("no agent could run on any of the problems (see the lines above)")
    print(table)
    print(f"outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    run_cli(main)
