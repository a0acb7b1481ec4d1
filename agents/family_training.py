"""Training a falsification policy on a family (``lftgym train --family NAME``), resumable.

Each training episode is one simulation of a fresh member of the family
(:func:`agents.family_vec.family_vec_env`: ``n_envs`` members per batch), observed through its
response so far, so the policy that comes out serves unseen members
(``agents.make("policy", path=OUT)``). Every ``checkpoint_episodes`` episodes the policy is
rolled out on ``validation`` members that training never draws (the family's ``validation``
stream), 5 rollouts each (the first deterministic), and scored against each member's best known
value: the exact answer where the family has one, else the best of a CMA-ES and a Monte Carlo
search of ``reference_budget`` simulations each (and the power iteration where the member has an
adjoint), computed once and kept in ``validation.json``.

Files in ``out``:

- ``config.json``: the settings and what the policy observes (read by :mod:`agents.policy`), and
  at the end the training cost (episodes, simulations, validation and reference simulations,
  seconds);
- ``model.zip``: the final SB3 model;
- ``checkpoint/model.zip``, ``checkpoint/state.json``: the model and the progress at the last
  checkpoint (also written on Ctrl-C); the same command run again continues from there. Each
  chunk between checkpoints is seeded by the seed and the episodes done, so PPO resumed from a
  checkpoint trains as the uninterrupted run does (from a Ctrl-C inside a chunk it goes on from
  where it stopped); SAC and TD3 resume with an empty replay buffer (it is not saved);
- ``learning_curve.csv`` / ``.png``: per checkpoint, the episodes and simulations so far, the
  median score of the training episodes since the last checkpoint (their fraction of the exact
  gain, or their objective) and the validation medians of the deterministic rollout and of the
  best of 5 rollouts as fractions of the best known value, drawn with that value as a line;
- ``validation.json``: the validation members and their best known values.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.base import CountingEvaluator, FalsificationResult
from agents.rl import algorithm_class, check_action_space, policy_rollouts
from lftgym.envs.family import Family, make_family
from lftgym.envs.response import ResponseView
from lftgym.errors import ConfigError

#: rollouts per validation member (the first deterministic)
VALIDATION_ROLLOUTS = 5
CURVE_FIELDS = ("episodes", "simulations", "seconds", "train_median", "validation_deterministic",
                "validation_best_of_5")


def default_kwargs(algo: str, n_envs: int, n_segments: int) -> dict:
    """SB3 settings for family training: PPO collects 2 episodes per env between updates, no
    discount (the rewards telescope to the objective)."""
    if algo == "ppo":
        n_steps = 2 * n_segments
        return {"n_steps": n_steps, "batch_size": max(n_steps * n_envs // 4, 2), "n_epochs": 5,
                "gamma": 1.0, "gae_lambda": 0.95}
    return {"gamma": 1.0, "learning_starts": 10 * n_segments * n_envs}


def episode_score(info: dict) -> float:
    """A finished training episode's score: its fraction of the exact gain where known (the
    stacked env's objective is one), else its objective."""
    fraction = info.get("fraction")
    return float(info["objective"] if fraction is None else fraction)


class Validation:
    """The validation members of a family, their best known values, and the policy's score on them.

    Parameters
    ----------
    family : Family
    members : int
        Members of the family's ``validation`` stream.
    window : int
        The policy's observation window.
    reference_budget : int
        Simulations of each reference search on members without an exact answer.
    cache : Path
        ``validation.json``: read if it holds the same family and members, else written.
    """

    def __init__(self, family: Family, *, members: int, window: int, reference_budget: int,
                 cache: Path, log=print) -> None:
        self.envs = [family.env(family.member("validation", i)) for i in range(members)]
        self.views = [ResponseView.of(env, window) for env in self.envs]
        key = {"family": family.spec(), "members": members, "reference_budget": reference_budget}
        stored = json.loads(cache.read_text()) if cache.exists() else {}
        if {k: stored.get(k) for k in key} == key:
            self.best_known, self.reference_simulations = stored["best_known"], stored["reference_simulations"]
        else:
            if members:
                log(f"computing the best known values of {members} validation members")
            self.best_known, self.reference_simulations = [], 0
            for env in self.envs:
                value, sims = best_known(family, env, reference_budget)
                self.best_known.append(value)
                self.reference_simulations += sims
            cache.write_text(json.dumps({**key, "best_known": self.best_known,
                                         "reference_simulations": self.reference_simulations}, indent=2))
        self.simulations = 0

    def score(self, model, seed: int) -> tuple[float, float]:
        """Median over members of the deterministic rollout's and of the best of 5 rollouts'
        fraction of the best known value."""
        det, best = [], []
        for i, (env, view, known) in enumerate(zip(self.envs, self.views, self.best_known)):
            result = FalsificationResult(agent="policy", seed=seed, budget=VALIDATION_ROLLOUTS)
            policy_rollouts(model, view, CountingEvaluator(env, result), np.random.default_rng([seed, i]))
            self.simulations += result.n_simulations
            det.append(result.objectives[0] / known)
            best.append(result.best_objective / known)
        return (float(np.median(det)), float(np.median(best))) if det else (np.nan, np.nan)


def chunk_seed(seed: int, episodes: int) -> int:
    """The seed of the training chunk that starts after ``episodes`` episodes (one integer < 2**32)."""
    return int(np.random.SeedSequence([seed, episodes]).generate_state(1)[0])


def has_adjoint(env) -> bool:
    """Whether ``env``'s simulator has an exact adjoint (the power iteration and gradients run)."""
    from lftgym.envs.gradients import check_gradients

    try:
        check_gradients(env)
    except ConfigError:
        return False
    return True


def best_known(family: Family, env, budget: int) -> tuple[float, int]:
    """A member's exact answer (0 simulations), else the best of CMA-ES, Monte Carlo and (where
    the member has an adjoint) the power iteration at ``budget`` simulations each."""
    exact = family.reference(env)
    if exact is not None:
        return float(exact), 0
    from agents import make

    names = ["cmaes", "monte-carlo"] + (["power"] if has_adjoint(env) else [])
    results = [make(name).run(env, budget, seed=0) for name in names]
    return max(r.best_objective for r in results), sum(r.n_simulations for r in results)


def train_family(*, family: Family | str, out: Path, episodes: int, n_envs: int = 64, seed: int = 0,
                 algo: str = "ppo", algo_kwargs: dict | None = None, window: int | None = None,
                 checkpoint_episodes: int | None = None, validation: int = 32,
                 reference_budget: int = 500, log=print) -> dict[str, Any]:
    """Train (or continue training) a policy on ``family``; see the module docstring.

    Returns the config written to ``out/config.json`` (with the training cost). Ctrl-C writes a
    checkpoint and raises ``KeyboardInterrupt`` again.

    Raises
    ------
    ConfigError
        For a checkpoint in ``out`` of another training (other settings), or settings SB3 refuses.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.family_vec import family_vec_env

    family = make_family(family)
    window = family.n_segments if window is None else window
    out = Path(out)
    per_chunk = checkpoint_episodes or max(n_envs, episodes // 20)
    settings = {"family": family.spec(), "algo": algo, "episodes": episodes, "n_envs": n_envs,
                "seed": seed, "window": window, "algo_kwargs": dict(algo_kwargs or {}),
                "checkpoint_episodes": per_chunk, "validation": validation,
                "reference_budget": reference_budget}
    venv = family_vec_env(family, n_envs=n_envs, window=window, seed=seed)
    check_action_space(algo, venv.action_space)
    cls = algorithm_class(algo)
    kwargs = {**default_kwargs(algo, n_envs, family.n_segments), **settings["algo_kwargs"]}
    checkpoint = out / "checkpoint"
    state = _read_state(checkpoint, settings)
    if state is None:
        state = {"settings": settings, "episodes": 0, "simulations": 0, "seconds": 0.0,
                 "validation_simulations": 0, "curve": []}
        try:
            model = cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
        except (AssertionError, TypeError, ValueError) as exc:
            raise ConfigError(f"{cls.__name__} cannot be made with {kwargs} ({type(exc).__name__}: "
                              f"{exc}); see help(stable_baselines3.{cls.__name__})") from exc
    else:
        log(f"resuming from the checkpoint in {checkpoint}: {state['episodes']} of {episodes} "
            f"episodes done ({state['seconds']:.0f} s of training so far)")
        model = cls.load(checkpoint / "model.zip", env=venv, device="cpu")
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    checks = Validation(family, members=validation, window=window, reference_budget=reference_budget,
                        cache=out / "validation.json", log=log)
    config = {**settings, "kind": "family", "sb3_class": cls.__name__,
              "observation": {"kind": "response", "window": window},
              "action_shape": list(venv.action_space.shape),
              "observation_shape": list(venv.observation_space.shape),
              "exact": family.exact}
    (out / "config.json").write_text(json.dumps(config, indent=2))

    from tqdm import tqdm

    bar = tqdm(total=episodes, initial=state["episodes"], desc=f"training {algo} on {family.name}",
               unit="episode", file=sys.stderr, mininterval=1.0, leave=False)
    scores: list[float] = []

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"]):
                if done:
                    scores.append(episode_score(info))
                    state["episodes"] += 1
                    bar.update(1)
            state["simulations"] = state["episodes"] + int(self._in_flight())
            return True

        def _in_flight(self) -> int:
            return int(np.sum(~np.asarray(self.locals["dones"], dtype=bool)))

    start = time.perf_counter()
    try:
        while state["episodes"] < episodes:
            goal = min(episodes, state["episodes"] + per_chunk)
            scores.clear()
            # a chunk is a function of the model, the seed and the episodes done (its members, its
            # actions, its minibatches), so a training resumed from a checkpoint repeats the
            # uninterrupted one; the reset drops no episode where PPO's rollouts are whole episodes
            model.set_random_seed(chunk_seed(seed, state["episodes"]))
            model._last_obs = None                     # SB3 resets the env (from that seed) in learn
            model.learn(total_timesteps=(goal - state["episodes"]) * family.n_segments,
                        reset_num_timesteps=False, callback=Count())
            before = checks.simulations
            det, best = checks.score(model, seed)
            state["validation_simulations"] += checks.simulations - before   # over every resume
            state["seconds"] += time.perf_counter() - start
            start = time.perf_counter()
            state["curve"].append({"episodes": state["episodes"], "simulations": state["simulations"],
                                   "seconds": state["seconds"],
                                   "train_median": float(np.median(scores)) if scores else np.nan,
                                   "validation_deterministic": det, "validation_best_of_5": best})
            _write_state(checkpoint, model, state)
            _write_curve(out, state["curve"], family, checks)
    except KeyboardInterrupt:
        state["seconds"] += time.perf_counter() - start
        _write_state(checkpoint, model, state)
        raise
    finally:
        bar.close()
    model.save(out / "model.zip")
    config["training"] = {"episodes": state["episodes"], "simulations": state["simulations"],
                          "validation_simulations": state["validation_simulations"],
                          "reference_simulations": checks.reference_simulations,
                          "seconds": state["seconds"]}
    config["validation_result"] = state["curve"][-1] if state["curve"] else None
    (out / "config.json").write_text(json.dumps(config, indent=2))
    return config


#: settings that a resumed training may change (how long it trains, how often it checkpoints)
RESUMABLE = ("episodes", "checkpoint_episodes")


def _read_state(checkpoint: Path, settings: dict) -> dict | None:
    path = checkpoint / "state.json"
    if not path.exists():
        return None
    state = json.loads(path.read_text())
    stored, given = state.get("settings", {}), json.loads(json.dumps(settings))
    differ = sorted(k for k in given if k not in RESUMABLE and stored.get(k) != given[k])
    state["settings"] = given
    if differ:
        raise ConfigError(f"{checkpoint} holds a checkpoint of a training with other settings "
                          f"({', '.join(differ)}); pass another --out, or delete {checkpoint} to "
                          "start afresh")
    return state


def _write_state(checkpoint: Path, model, state: dict) -> None:
    """The model and the progress, each written to a temporary file and renamed (a kill leaves
    the previous checkpoint or the new one, never half of one)."""
    checkpoint.mkdir(parents=True, exist_ok=True)
    model.save(checkpoint / "model.tmp.zip")
    os.replace(checkpoint / "model.tmp.zip", checkpoint / "model.zip")
    tmp = checkpoint / "state.tmp.json"
    tmp.write_text(json.dumps(state))
    os.replace(tmp, checkpoint / "state.json")


def _write_curve(out: Path, curve: list[dict], family: Family, checks: Validation) -> None:
    with open(out / "learning_curve.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(CURVE_FIELDS))
        writer.writeheader()
        writer.writerows(curve)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [row["episodes"] for row in curve]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if family.exact:
        ax.plot(x, [row["train_median"] for row in curve], label="training episodes (median)")
    ax.plot(x, [row["validation_deterministic"] for row in curve], label="validation: deterministic rollout")
    ax.plot(x, [row["validation_best_of_5"] for row in curve], label="validation: best of 5 rollouts")
    ax.axhline(1.0, color="k", lw=0.8, ls="--",
               label="exact answer" if family.exact else "best known (CMA-ES, Monte Carlo, power)")
    ax.set_xlabel("training episodes (simulations)")
    ax.set_ylabel("fraction of the " + ("exact gain" if family.exact else "best known value"))
    ax.set_title(f"{family.name}: {len(checks.envs)} validation members (median)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=120)
    plt.close(fig)
