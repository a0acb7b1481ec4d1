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
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

from agents._cli import ArgumentParser, add_env_arguments, env_from_args, json_object, run_cli
from lftgym._cli import run_command, writable_folder
from lftgym.errors import ConfigError


def parse_args(argv=None) -> argparse.Namespace:
    parser = ArgumentParser(prog="python -m agents.train", description=__doc__.split("\n")[0])
    add_env_arguments(parser, "lti-8")
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac", "td3"))
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--episodes", type=int, help="training episodes (simulations)")
    group.add_argument("--timesteps", type=int, help="training decision steps (whole episodes)")
    parser.add_argument("--rollouts", type=int, default=10, help="falsification rollouts after training")
    parser.add_argument("--algo-kwargs", default="{}", help="JSON keyword arguments of the SB3 class")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training (>= 0)")
    parser.add_argument("--out", required=True, help="output folder")
    args = parser.parse_args(argv)
    if args.episodes is None and args.timesteps is None:
        args.episodes = 200
    if (args.episodes is not None and args.episodes < 1) or (args.timesteps is not None
                                                             and args.timesteps < 1):
        parser.error("--episodes / --timesteps must be at least 1")
    if args.rollouts < 1:
        parser.error("--rollouts must be at least 1")
    if args.seed < 0:
        parser.error(f"--seed must be at least 0, got {args.seed}")
    for option, text in (("--algo-kwargs", args.algo_kwargs), ("--env-kwargs", args.env_kwargs)):
        try:
            json_object(text, option)
        except ConfigError as exc:
            parser.error(str(exc))
    return args


def learning_curve(result) -> tuple[np.ndarray, np.ndarray]:
    """Objectives of the training episodes, and the best so far."""
    obj = np.array([e.objective for e in result.evaluations if e.phase == "training"])
    return obj, (np.maximum.accumulate(obj) if obj.size else obj)


def main(argv=None) -> int:
    """Train, roll out and save (see the module docstring); returns the exit status.

    The output folder is checked before training; a mistake in the arguments ends with one
    ``error:`` line, Ctrl-C with one ``interrupted:`` line.
    """
    args = parse_args(argv)
    return run_command(lambda: _train(args), interrupted=f"nothing was saved in {args.out} (the model "
                       "and its results are written after the rollouts)")


def _train(args: argparse.Namespace) -> int:
    out = writable_folder(args.out)
    import torch

    torch.set_num_threads(1)
    from agents.base import env_dims
    from agents.rl import RLAgent, check_algo_kwargs

    algo_kwargs = check_algo_kwargs(args.algo, json.loads(args.algo_kwargs))
    env, env_kwargs = env_from_args(args)
    n_segments = env_dims(env)[1]
    episodes = args.episodes if args.episodes is not None else math.ceil(args.timesteps / n_segments)
    agent = RLAgent(algo=args.algo, train_episodes=episodes, algo_kwargs=algo_kwargs)
    with _EpisodeProgress(env, episodes, f"training {args.algo} on {args.env}") as counted:
        result = agent.run(counted, episodes + args.rollouts, seed=args.seed)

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


class _EpisodeProgress(gym.Wrapper):
    """A progress bar (tqdm, on stderr) over the training episodes that end in ``step``.

    The bar appears at the first step, so a setting refused before training (by the SB3 class,
    say) is one line with no bar before it. The rollouts after training run batched on the
    unwrapped env and are not counted.
    """

    def __init__(self, env: gym.Env, total: int, description: str) -> None:
        super().__init__(env)
        self.total, self.description, self.bar = total, description, None

    def step(self, action):
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.description, unit="episode",
                            file=sys.stderr, mininterval=1.0, leave=False)
        obs, reward, terminated, truncated, info = self.env.step(action)
        if (terminated or truncated) and self.bar.n < self.bar.total:
            self.bar.update(1)
        return obs, reward, terminated, truncated, info

    def __enter__(self) -> _EpisodeProgress:
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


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
