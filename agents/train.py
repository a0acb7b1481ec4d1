"""Train an RL falsifier and save it as an agent (``python -m agents.train``).

Two ways, each writing a folder that ``agents.make("policy", path=OUT)`` (and ``--agents
policy:path=OUT`` in the benchmark) loads as an agent:

- ``--env NAME`` (default ``lti-8``): a stable-baselines3 agent (:class:`agents.rl.RLAgent`)
  trained on one falsification env for ``--episodes`` episodes (or ``--timesteps`` decision steps,
  rounded up to whole episodes), each one simulation, then rolled out ``--rollouts`` times (the
  first deterministically). It prints the env's exact answer where there is one and the fraction
  of it reached. Writes ``model.zip``, ``config.json`` (the settings, the env spec, what the policy
  observes: the env's own observation), ``learning_curve.csv`` / ``.png`` (per training episode,
  its objective and the best so far; the exact answer as a line), ``result.json`` (the full
  :class:`~agents.base.FalsificationResult`).
- ``--family SPEC``: a policy trained on a family of envs, a fresh member per episode,
  ``--n-envs`` members per batch, observing the response so far
  (:mod:`agents.family_training`, which says what it writes); checkpoints every
  ``--checkpoint-every`` episodes (and at Ctrl-C or SIGTERM), and the same command run again
  continues from the last one and says so.

Examples::

    python -m agents.train --env lti-8 --algo ppo --episodes 300 --seed 0 --out runs/ppo-lti8
    python -m agents.train --family lti --episodes 100000 --out runs/policy-lti
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np

from agents._cli import ArgumentParser, add_env_arguments, env_from_args, json_object, run_cli
from lftgym._cli import run_command, writable_folder
from lftgym.errors import ConfigError


def parse_args(argv=None) -> argparse.Namespace:
    parser = ArgumentParser(prog="python -m agents.train", description=__doc__.split("\n")[0])
    add_env_arguments(parser, "lti-8")
    parser.set_defaults(env=None)                  # lti-8 unless --family is given
    parser.add_argument("--family", help="train on a family of envs (lti, small, saturated, uas, or "
                        "NAME:key=value,...: lftgym.envs.family.make_family) instead of one --env")
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac", "td3"))
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--episodes", type=int, help="training episodes (simulations; default 200 "
                       "on an env, 100000 on a family)")
    group.add_argument("--timesteps", type=int, help="training decision steps (whole episodes)")
    parser.add_argument("--rollouts", type=int, default=10, help="--env: falsification rollouts after training")
    parser.add_argument("--n-envs", type=int, default=64, help="--family: members per batch (default 64)")
    parser.add_argument("--window", type=int, default=None,
                        help="--family: segments of response history observed (default: all of a run)")
    parser.add_argument("--checkpoint-every", type=int, default=None,
                        help="--family: episodes between checkpoints (default a twentieth of --episodes)")
    parser.add_argument("--validation", type=int, default=32,
                        help="--family: validation members scored at each checkpoint (default 32)")
    parser.add_argument("--reference-budget", type=int, default=500,
                        help="--family: simulations of each search for a validation member's best "
                        "known value where there is no exact answer (default 500)")
    parser.add_argument("--algo-kwargs", default="{}", help="JSON keyword arguments of the SB3 class")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training (>= 0)")
    parser.add_argument("--out", required=True, help="output folder")
    args = parser.parse_args(argv)
    if args.family is not None and (args.env is not None or args.env_kwargs != "{}"):
        parser.error("give --env or --family, not both")
    if args.family is None and args.env is None:
        args.env = "lti-8"
    if args.episodes is None and args.timesteps is None:
        args.episodes = 200 if args.family is None else 100_000
    for option in ("n_envs", "window", "validation", "reference_budget", "checkpoint_every"):
        value = getattr(args, option)
        if value is not None and value < (0 if option == "validation" else 1):
            parser.error(f"--{option.replace('_', '-')} must be at least "
                         f"{0 if option == 'validation' else 1}, got {value}")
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
    if args.family is not None:
        with _terminate_as_interrupt():
            return run_command(lambda: _train_family(args), interrupted=lambda: _checkpoint_saved(args.out))
    return run_command(lambda: _train(args), interrupted=f"nothing was saved in {args.out} (the model "
                       "and its results are written after the rollouts)")


@contextmanager
def _terminate_as_interrupt():
    """SIGTERM (``kill PID``, a batch system's stop) as Ctrl-C while a family trains, so it too
    saves a checkpoint; a run started in the background by a shell ignores Ctrl-C's SIGINT."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _checkpoint_saved(out: str) -> str:
    state = Path(out) / "checkpoint" / "state.json"
    if not state.exists():
        return f"nothing was saved in {out}/ (no checkpoint was reached)"
    episodes = json.loads(state.read_text())["episodes"]
    return (f"a checkpoint at episode {episodes} is saved in {state.parent}/; run the same command "
            "again to continue from there")


def _train_family(args: argparse.Namespace) -> int:
    out = writable_folder(args.out)
    import torch

    torch.set_num_threads(1)
    from agents.family_training import train_family
    from agents.rl import check_algo_kwargs
    from lftgym.envs.family import make_family

    family = make_family(args.family)
    algo_kwargs = check_algo_kwargs(args.algo, json.loads(args.algo_kwargs))
    episodes = args.episodes if args.episodes is not None else math.ceil(args.timesteps / family.n_segments)
    config = train_family(family=family, out=out, episodes=episodes, n_envs=args.n_envs, seed=args.seed,
                          algo=args.algo, algo_kwargs=algo_kwargs, window=args.window,
                          checkpoint_episodes=args.checkpoint_every, validation=args.validation,
                          reference_budget=args.reference_budget)
    cost, last = config["training"], config["validation_result"]
    known = "exact answer" if family.exact else "best known value"
    scored = (f"; on {args.validation} validation members the deterministic rollout reaches a median "
              f"{last['validation_deterministic']:.3f} of the {known}, the best of 5 rollouts "
              f"{last['validation_best_of_5']:.3f}" if last and args.validation else "")
    print(f"trained {args.algo} on the family {family.spec()} for {cost['episodes']} episodes "
          f"({cost['simulations']} simulations, {cost['seconds']:.0f} s){scored}; saved to {out}/ "
          f"(use it as agents.make('policy', path='{out}'))")
    return 0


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
    exact = _exact_answer(env)
    config = {"kind": "env", "env": args.env, "env_kwargs": env_kwargs, "algo": args.algo,
              "episodes": episodes, "timesteps": episodes * n_segments, "rollouts": args.rollouts,
              "seed": args.seed, "agent": agent.settings(), "sb3_class": type(agent.model_).__name__,
              "observation": {"kind": "env"}, "exact": exact}
    (out / "config.json").write_text(json.dumps(config, indent=2))
    result.save(out / "result.json")
    obj, best = learning_curve(result)
    with open(out / "learning_curve.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["episode", "objective", "best_so_far"])
        writer.writerows((i + 1, o, b) for i, (o, b) in enumerate(zip(obj, best)))
    _plot(obj, best, out / "learning_curve.png", f"{args.algo} on {args.env}", exact)
    rollout_best = max(e.objective for e in result.evaluations if e.phase == "search")
    reached = "" if exact is None else (f"; the exact answer is {exact:.6g}: training reached "
                                        f"{best[-1] / exact:.3f} of it, the rollouts {rollout_best / exact:.3f}")
    print(f"trained {args.algo} for {episodes} episodes: best training objective {best[-1]:.6g}, "
          f"best of {args.rollouts} rollouts {rollout_best:.6g}{reached}; saved to {out}/ (use it "
          f"as agents.make('policy', path='{out}'))")
    return 0


def _exact_answer(env) -> float | None:
    """The env's exact answer (an LTI ErrorGain pair), else None."""
    from lftgym.envs import exact_gain

    try:
        return float(exact_gain(env)[0])
    except ConfigError:
        return None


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


def _plot(obj: np.ndarray, best: np.ndarray, path: Path, title: str, exact: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(1, obj.size + 1)
    ax.plot(x, obj, ".", ms=3, alpha=0.5, label="episode objective")
    ax.plot(x, best, label="best so far")
    if exact is not None:
        ax.axhline(exact, color="k", lw=0.8, ls="--", label="exact answer")
    ax.set_xlabel("training episode (simulation)")
    ax.set_ylabel("objective")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    run_cli(main)
