"""Train an RL falsifier and save it (``python -m agents.train``).

Trains a stable-baselines3 agent (:class:`agents.rl.RLAgent`) on a falsification env for
``--episodes`` episodes (or ``--timesteps`` decision steps, rounded up to whole episodes), each one
simulation, then rolls the trained policy out ``--rollouts`` times (the first deterministically).
Writes to ``--out``:

- ``model.zip``: the SB3 model (``stable_baselines3.PPO.load(...)`` etc.);
- ``config.json``: the command's settings, the agent's settings and the env spec;
- ``learning_curve.csv``: per training episode, its objective and the best so far;
- ``learning_curve.png``: the same as a plot;
- ``result.json``: the full :class:`~agents.base.FalsificationResult` (training and rollouts).

Example::

    python -m agents.train --env lti-8 --algo ppo --episodes 300 --seed 0 --out runs/ppo-lti8
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from agents._cli import add_env_arguments, env_from_args, run_cli


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m agents.train", description=__doc__.split("\n")[0])
    add_env_arguments(parser, "lti-8")
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac", "td3"))
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--episodes", type=int, help="training episodes (simulations)")
    group.add_argument("--timesteps", type=int, help="training decision steps (whole episodes)")
    parser.add_argument("--rollouts", type=int, default=10, help="falsification rollouts after training")
    parser.add_argument("--algo-kwargs", default="{}", help="JSON keyword arguments of the SB3 class")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="output folder")
    args = parser.parse_args(argv)
    if args.episodes is None and args.timesteps is None:
        args.episodes = 200
    if (args.episodes is not None and args.episodes < 1) or (args.timesteps is not None
                                                             and args.timesteps < 1):
        parser.error("--episodes / --timesteps must be at least 1")
    if args.rollouts < 1:
        parser.error("--rollouts must be at least 1")
    return args


def learning_curve(result) -> tuple[np.ndarray, np.ndarray]:
    """Objectives of the training episodes, and the best so far."""
    obj = np.array([e.objective for e in result.evaluations if e.phase == "training"])
    return obj, (np.maximum.accumulate(obj) if obj.size else obj)


def main(argv=None) -> int:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from agents.base import env_dims
    from agents.rl import RLAgent

    env, env_kwargs = env_from_args(args)
    n_segments = env_dims(env)[1]
    episodes = args.episodes if args.episodes is not None else math.ceil(args.timesteps / n_segments)
    agent = RLAgent(algo=args.algo, train_episodes=episodes,
                    algo_kwargs=json.loads(args.algo_kwargs))
    result = agent.run(env, episodes + args.rollouts, seed=args.seed)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    agent.model_.save(out / "model.zip")
    config = {"env": args.env, "env_kwargs": env_kwargs, "algo": args.algo, "episodes": episodes,
              "timesteps": episodes * n_segments, "rollouts": args.rollouts, "seed": args.seed,
              "agent": agent.settings(), "sb3_class": type(agent.model_).__name__}
    (out / "config.json").write_text(json.dumps(config, indent=2))
    result.save(out / "result.json")
    obj, best = learning_curve(result)
    with open(out / "learning_curve.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["episode", "objective", "best_so_far"])
        writer.writerows((i + 1, o, b) for i, (o, b) in enumerate(zip(obj, best)))
    _plot(obj, best, out / "learning_curve.png", f"{args.algo} on {args.env}")
    rollout_best = max(e.objective for e in result.evaluations if e.phase == "search")
    print(f"trained {args.algo} for {episodes} episodes: best training objective {best[-1]:.6g}, "
          f"best of {args.rollouts} rollouts {rollout_best:.6g}; saved to {out}/")
    return 0


def _plot(obj: np.ndarray, best: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(1, obj.size + 1)
    ax.plot(x, obj, ".", ms=3, alpha=0.5, label="episode objective")
    ax.plot(x, best, label="best so far")
    ax.set_xlabel("training episode (simulation)")
    ax.set_ylabel("objective")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    run_cli(main)
