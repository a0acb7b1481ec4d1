"""Transfer of a trained falsification policy to members of its family it never saw.

Trains a policy on a family (``lftgym train --family``; skipped when ``--policy`` already holds
one, resumed when it holds a checkpoint), then falsifies ``--members`` held-out members (the
family's ``held-out`` stream) and one hidden member (the ``hidden`` stream, index drawn from
``--hidden-seed``; training and validation never draw from either stream) at each budget of
``--budgets`` (default 1, 5, 20, 100), each agent a fresh run per budget and seed: the policy
alone, the policy refined by the power iteration (where the members have an adjoint) and by
CMA-ES around its proposal, against CMA-ES, Monte Carlo and the power iteration from scratch.

Each run is scored as the fraction of the member's best known value: its exact answer where the
family has one, else the best of every run here and of reference searches of ``--reference-budget``
simulations each on that member (CMA-ES, Monte Carlo, and power where the member has an adjoint:
:func:`agents.family_training.best_known`). Prints, per agent and budget, the median (and
quartiles) over members and seeds, the simulations each agent needs for 0.9 (from its largest
budget's curves), and the training cost separately (episodes, simulations, validation and
reference simulations, wall time).
Writes ``transfer.csv`` (one row per run), ``transfer.json`` and ``transfer.png`` (fraction of the
best known value against the budget) to ``--out``.

Usage::

    OPENBLAS_NUM_THREADS=1 nice -n 10 python benchmarks/bench_transfer.py --family lti \\
        --policy runs/policy-lti --train-episodes 150000 --out runs/transfer-lti
    OPENBLAS_NUM_THREADS=1 nice -n 10 python benchmarks/bench_transfer.py --family saturated \
        --policy runs/policy-saturated --budgets 1 5 20 --reference-budget 200 --out runs/transfer-sat
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

import agents
from agents.family_training import best_known as reference_value
from agents.family_training import has_adjoint
from lftgym.envs.family import make_family

AGENTS = ("policy", "policy+power", "policy+cmaes", "cmaes", "monte-carlo", "power")
GRADIENT = ("policy+power", "power")


def run_all(family, policy: Path, members: list, budgets: list[int], seeds: int, log=print) -> list[dict]:
    """Every (member, agent, budget, seed) run; rows with the best objective and wall time."""
    rows = []
    for index, (label, member) in enumerate(members):
        env = family.env(member)
        names = [a for a in AGENTS if a not in GRADIENT or has_adjoint(env)]
        made = {name: agents.make(name, path=str(policy)) if name.startswith("policy") else agents.make(name)
                for name in names}
        start = time.perf_counter()
        for name in names:
            for budget in budgets:
                if name in GRADIENT and budget < (3 if name == "policy+power" else 2):
                    continue                       # below the proposal plus one forward run + adjoint
                for seed in range(seeds):
                    t0 = time.perf_counter()
                    result = made[name].run(env, budget, seed=seed)
                    rows.append({"member": label, "agent": name, "budget": budget, "seed": seed,
                                 "best": result.best_objective, "simulations": result.n_simulations,
                                 "wall_s": time.perf_counter() - t0, "curve": result.curve.tolist()})
        log(f"  member {index + 1}/{len(members)} ({label}): {time.perf_counter() - start:.1f} s")
    return rows


def best_known(family, members: list, rows: list[dict], reference_budget: int) -> dict[str, float]:
    """Each member's exact answer, or the best of the runs here and of the reference searches of
    training's validation (:func:`agents.family_training.best_known`)."""
    known = {}
    for label, member in members:
        value, _ = reference_value(family, family.env(member), reference_budget)
        known[label] = value if family.exact else max([value] + [r["best"] for r in rows
                                                                 if r["member"] == label])
    return known


def summarise(rows: list[dict], known: dict[str, float], budgets: list[int]) -> list[dict]:
    """Median and quartiles over members and seeds of the fraction of the best known value."""
    table = []
    for name in AGENTS:
        for budget in budgets:
            frac = [r["best"] / known[r["member"]] for r in rows if r["agent"] == name and r["budget"] == budget]
            if frac:
                q1, med, q3 = np.percentile(frac, [25, 50, 75])
                table.append({"agent": name, "budget": budget, "runs": len(frac), "median": med,
                              "q1": q1, "q3": q3, "min": min(frac)})
    return table


def sims_to(rows: list[dict], known: dict[str, float], name: str, level: float) -> str:
    """Median simulations the agent's largest-budget runs need to reach ``level``."""
    top = max(r["budget"] for r in rows if r["agent"] == name)
    need = []
    for r in rows:
        if r["agent"] == name and r["budget"] == top:
            hit = np.flatnonzero(np.asarray(r["curve"]) >= level * known[r["member"]])
            need.append(hit[0] + 1 if hit.size else np.inf)
    med = np.median(need)
    return f"> {top}" if not np.isfinite(med) else f"{med:.0f}"


def plot(table: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name in AGENTS:
        rows = [t for t in table if t["agent"] == name]
        if rows:
            x = [t["budget"] for t in rows]
            ax.plot(x, [t["median"] for t in rows], marker="o", label=name)
            ax.fill_between(x, [t["q1"] for t in rows], [t["q3"] for t in rows], alpha=0.12)
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="best known")
    ax.set_xscale("log")
    ax.set_xlabel("budget (simulations)")
    ax.set_ylabel("fraction of the best known value")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--family", default="lti", help="family spec (lftgym.envs.family.make_family)")
    parser.add_argument("--policy", required=True, help="policy folder (trained here if it holds none)")
    parser.add_argument("--train-episodes", type=int, default=100_000)
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--window", type=int, default=None, help="default: all segments of a run")
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--members", type=int, default=20, help="held-out members (default 20)")
    parser.add_argument("--hidden-seed", type=int, default=2026, help="seed of the hidden member's index")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per member and agent (default 3)")
    parser.add_argument("--budgets", type=int, nargs="+", default=[1, 5, 20, 100])
    parser.add_argument("--reference-budget", type=int, default=1000,
                        help="simulations of each reference search per member without an exact answer")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    out, policy = Path(args.out), Path(args.policy)
    out.mkdir(parents=True, exist_ok=True)
    family = make_family(args.family)
    if not (policy / "model.zip").exists():
        from agents.family_training import train_family

        policy.mkdir(parents=True, exist_ok=True)
        print(f"training a policy on {family.spec()} in {policy}")
        train_family(family=family, out=policy, episodes=args.train_episodes, n_envs=args.n_envs,
                     seed=args.train_seed, window=args.window)
    config = json.loads((policy / "config.json").read_text())
    hidden = int(np.random.default_rng(args.hidden_seed).integers(2**31))
    members = [(f"held-out {i}", family.member("held-out", i)) for i in range(args.members)]
    members.append((f"hidden {hidden}", family.member("hidden", hidden)))
    print(f"falsifying {args.members} held-out members and the hidden member {hidden} of "
          f"{family.spec()} at budgets {args.budgets}, {args.seeds} seeds each")
    start = time.perf_counter()
    rows = run_all(family, policy, members, args.budgets, args.seeds)
    known = best_known(family, members, rows, args.reference_budget)
    table = summarise(rows, known, args.budgets)
    reference = "exact gain" if family.exact else (f"best known (runs here, CMA-ES, Monte Carlo and, with "
                                                    f"an adjoint, power x{args.reference_budget} each)")
    print(f"\nfraction of the {reference}: median [quartiles] over {args.members + 1} members x "
          f"{args.seeds} seeds ({time.perf_counter() - start:.0f} s)")
    print(f"{'agent':14s}" + "".join(f"{'budget ' + str(b):>22s}" for b in args.budgets))
    for name in AGENTS:
        cells = {t["budget"]: t for t in table if t["agent"] == name}
        if cells:
            print(f"{name:14s}" + "".join(
                f"{cells[b]['median']:8.3f} [{cells[b]['q1']:.2f}, {cells[b]['q3']:.2f}]" if b in cells
                else f"{'-':>22s}" for b in args.budgets))
    hidden_rows = {(r["agent"], r["budget"]): r["best"] / known[r["member"]] for r in rows
                   if r["member"].startswith("hidden") and r["seed"] == 0}
    print(f"hidden member {hidden} (seed 0): " + ", ".join(
        f"{name}@{b} {hidden_rows[(name, b)]:.3f}" for name in AGENTS for b in args.budgets
        if (name, b) in hidden_rows))
    print(f"simulations to 0.9 (median, from the runs at budget {max(args.budgets)}): " + ", ".join(
        f"{name} {sims_to(rows, known, name, 0.9)}" for name in AGENTS if any(r["agent"] == name for r in rows)))
    cost = config.get("training", {})
    print(f"training cost (separate): {cost.get('episodes')} episodes = {cost.get('simulations')} "
          f"simulations, {cost.get('validation_simulations')} validation and "
          f"{cost.get('reference_simulations')} reference simulations, {cost.get('seconds', 0):.0f} s "
          f"wall ({config.get('family')})")
    with open(out / "transfer.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["member", "agent", "budget", "seed", "best", "fraction",
                                                "simulations", "wall_s"])
        writer.writeheader()
        for r in rows:
            writer.writerow({**{k: r[k] for k in ("member", "agent", "budget", "seed", "best",
                                                  "simulations", "wall_s")},
                             "fraction": r["best"] / known[r["member"]]})
    (out / "transfer.json").write_text(json.dumps({"family": family.spec(), "policy": str(policy),
                                                   "training": cost, "best_known": known,
                                                   "summary": table}, indent=2))
    plot(table, out / "transfer.png", f"{family.name}: {args.members} held-out + 1 hidden members, "
         f"policy trained {cost.get('episodes')} episodes")
    print(f"outputs in {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
