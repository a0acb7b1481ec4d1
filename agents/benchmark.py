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

Writes ``runs.csv`` (one row per run), ``summary.csv``, ``table.md``, ``results.json`` (with the
curves and best parameters) and ``curves-<problem>.png`` to ``--out``, and prints the table.
Examples::

    python -m agents.benchmark --quick
    python -m agents.benchmark --problems lti-20 --agents cmaes monte-carlo --seeds 10 --budget 400
    python -m agents.benchmark --problems lti-20 lti-24 lti-40 --agents power gradient \
        seeded:agent=cmaes cmaes --seeds 10 --budget 50
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from agents import NAMES, make
from agents._cli import run_cli
from agents.problems import PROBLEMS, problem
from lftgym._cli import run_command, writable_folder
from lftgym.errors import ConfigError

DEFAULT_AGENTS = ("monte-carlo", "quasi-random", "cmaes", "staliro-sa", "staliro-ce", "ppo", "sac",
                  "psy-uniform", "psy-annealing", "power", "gradient", "seeded:agent=cmaes")
STALIRO = ("staliro-sa", "staliro-ce")
#: agents that need the env's exact gradients (lftgym.envs.gradients); rows skipped elsewhere
GRADIENT_AGENTS = ("power", "gradient")


def agent_unsupported(prob, env, agent_name: str, settings: dict) -> str | None:
    """Why the agent cannot run on this problem (no adjoint, no seeding model), or None."""
    from lftgym.envs.gradients import check_gradients

    inner = settings.get("agent", "cmaes") if agent_name == "seeded" else agent_name
    if agent_name == "seeded" and "model" not in settings and prob.seed_model is None:
        return "the problem has no seeding model"
    if inner in GRADIENT_AGENTS:
        try:
            check_gradients(env)
        except ConfigError as exc:
            return str(exc)
    return None


def parse_agent(spec: str) -> tuple[str, dict]:
    """``"name"`` or ``"name:key=value,key=value"`` (values as Python literals) -> (name, settings)."""
    name, _, rest = spec.partition(":")
    settings = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"agent setting {item!r} in {spec!r} must read key=value")
        try:
            settings[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            settings[key] = value
    if name not in NAMES:
        raise ConfigError(f"unknown agent {name!r}; known agents: {', '.join(NAMES)}")
    return name, settings


def sims_to(curve: np.ndarray, level: float) -> int | None:
    """Simulations (1-based) until the curve first reaches ``level``, None if it never does."""
    hit = np.flatnonzero(curve >= level)
    return int(hit[0]) + 1 if hit.size else None


def _median_sims(values: list[int | None]) -> str:
    med = np.median([np.inf if v is None else v for v in values])
    return "never" if not np.isfinite(med) else f"{med:.0f}"


def run_problem(prob, env, agent_specs: list[str], seeds: list[int], budget: int, scaled: set[str],
                scale: int, threshold_fraction: float, log=print) -> dict:
    """Run every agent and seed on one problem (a :class:`~agents.problems.Problem` and its env)."""
    name = prob.name
    exact = prob.exact_gain(env)
    runs = []
    for spec in agent_specs:
        agent_name, settings = parse_agent(spec)
        why = agent_unsupported(prob, env, agent_name, settings)
        if why is not None:
            log(f"  {name:10s} skipping {spec}: {why}")
            continue
        if agent_name == "seeded" and "model" not in settings:
            settings["model"] = prob.seed_model()
        budgets = [budget] + ([budget * scale] if agent_name in scaled and scale > 1 else [])
        for b in budgets:
            label = spec + (f" x{scale}" if b != budget else "")
            for seed in seeds:
                kwargs = dict(settings)
                if agent_name in STALIRO and "spec" not in kwargs and "threshold" not in kwargs:
                    # the property 'objective < threshold'; the benchmark scores falsification itself
                    kwargs["threshold"] = threshold_fraction * exact if exact is not None else 0.0
                    kwargs.setdefault("stop_on_falsification", False)
                start = time.perf_counter()
                result = make(agent_name, **kwargs).run(env, b, seed=seed)
                wall = time.perf_counter() - start
                runs.append({"problem": name, "agent": label, "seed": seed, "budget": b,
                             "n_simulations": result.n_simulations,
                             "n_training": result.n_training_simulations,
                             "best": result.best_objective, "wall_s": wall,
                             "best_params": result.best_params.tolist(),
                             "curve": result.curve.tolist()})
                log(f"  {name:10s} {label:22s} seed {seed}: best {result.best_objective:.6g} "
                    f"({result.n_simulations} sims, {wall:.1f} s)")
    best_known = exact if exact is not None else max(r["best"] for r in runs)
    return {"problem": name, "description": prob.description, "exact": exact,
            "best_known": best_known, "threshold": threshold_fraction * best_known, "runs": runs}


def _runs_by_label(block: dict) -> dict[str, list[dict]]:
    """The runs of a problem block grouped by agent label, labels in first-run order."""
    groups: dict[str, list[dict]] = {}
    for r in block["runs"]:
        groups.setdefault(r["agent"], []).append(r)
    return groups


def summarise(block: dict) -> list[dict]:
    """One summary row per agent label of a problem block."""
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


def available_agents(specs: list[str], log=print) -> list[str]:
    """The agent specs whose optional dependencies are installed (the others skipped with a message)."""
    keep = []
    for spec in specs:
        name, _ = parse_agent(spec)
        if name.startswith("psy-"):
            from agents.psytaliro import _import_staliro

            try:
                _import_staliro()
            except ConfigError:
                log(f"skipping {spec}: PSY-TaLiRo is not installed (pip install 'lftgym[psytaliro]')")
                continue
        keep.append(spec)
    return keep


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m agents.benchmark",
                                     description=__doc__.split("\n")[0])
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
    return args


def main(argv=None) -> int:
    """Run the benchmark (see the module docstring); returns the exit status.

    The output folder is checked before the first run; the outputs are rewritten after each
    problem, so Ctrl-C keeps the problems completed.
    """
    args = parse_args(argv)
    done: list[str] = []

    def saved() -> str:
        return (f"the results of {', '.join(done)} are in {args.out}/" if done else
                f"nothing was saved (the outputs in {args.out}/ are written after each problem)")

    return run_command(lambda: _benchmark(args, done), interrupted=saved)


def _benchmark(args: argparse.Namespace, done: list[str]) -> int:
    out = writable_folder(args.out)
    import torch

    torch.set_num_threads(1)
    agents = available_agents(list(args.agents or DEFAULT_AGENTS))
    blocks = []
    for name in args.problems or PROBLEMS:
        try:
            prob = problem(name)
            env = prob.make()
        except (ConfigError, ImportError, AttributeError) as exc:
            print(f"skipping problem {name}: {exc}")
            continue
        print(f"problem {name}")
        blocks.append(run_problem(prob, env, agents, list(range(args.seeds)), args.budget,
                                  set(args.scaled), args.scale, args.threshold_fraction))
        table = write_outputs(blocks, out)  # after each problem: partial runs keep results
        done.append(name)
    if not blocks:
        print("no problem could be run", file=sys.stderr)
        return 1
    print(table)
    print(f"outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    run_cli(main)
