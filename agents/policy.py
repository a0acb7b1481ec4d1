"""Saved policies as agents: ``policy``, and ``policy+power``, ``policy+gradient``, ``policy+cmaes``.

A policy trained by ``lftgym train`` (``--env``: on one env; ``--family``: on a family of them)
is a folder holding ``model.zip`` (the stable-baselines3 model) and ``config.json`` (how it was
trained, and what it observes). :class:`PolicyAgent` loads it and falsifies with rollouts of the
policy, each one simulation under the usual budget: the first ``deterministic_rollouts``
deterministic, the rest stochastic, all as one batch where the env allows. A policy trained on a
family observes the response so far (:class:`~lftgym.envs.response.ResponseView`), so it runs on
any ErrorGain env with the family's numbers of searched signals and error outputs; a policy
trained on one env observes that env's own observation.

:class:`RefinedPolicy` proposes with ``proposals`` rollouts and refines the best of them with a
local method started from it: the power iteration or projected gradient ascent where the env has
an adjoint, CMA-ES around it (step ``sigma0``) where it does not. Every rollout, forward run and
adjoint is a simulation of the same counter (:class:`~agents.gradient.GradientOracle` charges an
adjoint as the simulations it costs); the local method's first run simulates the proposal again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agents._checks import check_float, check_int
from agents.base import Agent, CountingEvaluator
from agents.rl import algorithm_class, policy_rollouts
from lftgym.errors import ConfigError

#: the local methods of :class:`RefinedPolicy`
REFINERS = ("power", "gradient", "cmaes")


def load_policy(path) -> tuple[Any, dict]:
    """The SB3 model and the training config of a policy folder (or of its ``model.zip``).

    Raises
    ------
    ConfigError
        For a path without ``model.zip`` and ``config.json``, or a config that names no SB3 class.
    """
    folder = Path(path)
    if folder.suffix == ".zip":
        folder = folder.parent
    model_file, config_file = folder / "model.zip", folder / "config.json"
    if not (model_file.is_file() and config_file.is_file()):
        raise ConfigError(f"{path} holds no trained policy (model.zip and config.json); train one "
                          "with 'lftgym train --family NAME --out DIR' (or --env) and pass that DIR")
    try:
        config = json.loads(config_file.read_text())
        algo = config["algo"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{config_file} is not the config.json of lftgym train ({exc!r}); retrain "
                          "the policy") from None
    model = algorithm_class(algo).load(model_file, device="cpu")
    return model, config


class PolicyAgent(Agent):
    """Rollouts of a saved policy (``agents.make("policy", path=...)``).

    Parameters
    ----------
    path : str or path
        The folder ``lftgym train`` wrote (``model.zip`` and ``config.json``).
    deterministic_rollouts : int
        Rollouts of the deterministic policy first; the rest of the budget stochastic.
    rollout_noise : float
        Standard deviation of the Gaussian noise added to the stochastic rollouts of a policy that
        is deterministic (TD3); PPO and SAC sample from their own action distribution.
    """

    name = "policy"

    def __init__(self, *, path=None, deterministic_rollouts: int = 1, rollout_noise: float = 0.1) -> None:
        if path is None:
            raise ConfigError("a policy agent needs path=DIR, the folder that 'lftgym train' wrote "
                              "(agents.make('policy', path=DIR) or the spec 'policy:path=DIR')")
        self.path = str(path)
        self.deterministic_rollouts = check_int(deterministic_rollouts, "deterministic_rollouts", 0)
        self.rollout_noise = check_float(rollout_noise, "rollout_noise", 0.0)
        self._model, self._config = load_policy(path)

    @property
    def window(self) -> int | None:
        """Segments of response history the policy observes (None: it observes its env's own)."""
        observation = self._config.get("observation", {"kind": "env"})
        return int(observation["window"]) if observation["kind"] == "response" else None

    def observed(self, env):
        """The env the policy acts in: ``env``'s response view, or ``env`` itself (checked)."""
        if self.window is not None:
            from lftgym.envs.response import ResponseView

            view = ResponseView.of(env, self.window)
        else:
            view = env
        want = (self._model.observation_space.shape, self._model.action_space.shape)
        have = (view.observation_space.shape, view.action_space.shape)
        if want != have:
            trained = self._config.get("family") or self._config.get("env")
            raise ConfigError(f"the policy in {self.path} (trained on {trained}) takes observations of "
                              f"shape {want[0]} and gives actions of shape {want[1]}; this env has "
                              f"{have[0]} and {have[1]}: train a policy on a family with this env's "
                              "searched signals and error outputs")
        return view

    def propose(self, env, evaluator: CountingEvaluator, seed: int | None, n: int) -> None:
        """Spend ``n`` simulations on rollouts of the policy (recorded in ``evaluator``)."""
        rng = np.random.default_rng(None if seed is None else [seed, 1])
        noise = self.rollout_noise if self._config.get("algo") == "td3" else 0.0
        policy_rollouts(self._model, self.observed(env), evaluator, rng,
                        deterministic=self.deterministic_rollouts, noise=noise, n=n)

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        self.propose(env, evaluator, seed, evaluator.remaining)
        evaluator.result.extras.update(rollouts=evaluator.result.n_search_simulations)


class RefinedPolicy(Agent):
    """A policy's proposal refined by a local method (``agents.make("policy+power", path=...)``).

    Parameters
    ----------
    refine : {"power", "gradient", "cmaes"}
        The local method (fixed by the agent's name).
    path : str or path
        The policy folder.
    proposals : int
        Rollouts of the policy before the refinement (the first deterministic).
    sigma0 : float
        ``cmaes`` only: CMA-ES's initial step around the proposal (in the unit box; CMA-ES from
        scratch starts with a sixth of the box width).
    **settings
        The local method's own settings (e.g. ``method`` of ``power``).

    Notes
    -----
    A budget below the proposals plus one step of the local method (one forward run and its
    adjoint for ``power`` and ``gradient``) spends what it has on proposals only.
    """

    def __init__(self, *, refine: str, path=None, proposals: int = 1, sigma0: float = 0.1,
                 **settings) -> None:
        from agents import make

        if refine not in REFINERS:
            raise ConfigError(f"refine must be one of {REFINERS}, got {refine!r}")
        self.refine = refine
        self.proposals = check_int(proposals, "proposals", 1)
        self.sigma0 = check_float(sigma0, "sigma0", 0.0, open_low=True)
        if "x0" in settings:
            raise ConfigError(f"policy+{refine} starts {refine} from the policy's proposal; drop x0")
        self.inner_settings = dict(settings)
        try:                                         # the local method's settings, checked now
            make(refine, **self.inner_settings)
        except ConfigError as exc:
            raise ConfigError(f"policy+{refine}, the settings of {refine}: {exc}") from None
        self._policy = PolicyAgent(path=path)
        self.path = self._policy.path

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"policy+{self.refine}"

    def observed(self, env):
        """The env the policy acts in (:meth:`PolicyAgent.observed`)."""
        return self._policy.observed(env)

    def _step_cost(self, env) -> int:
        if self.refine == "cmaes":
            return 1
        from lftgym.envs.gradients import gradient_cost

        return gradient_cost(env)              # a ConfigError for an env without an adjoint

    def _search(self, env, evaluator: CountingEvaluator, seed: int | None) -> None:
        from agents import make

        step = self._step_cost(env)
        self._policy.propose(env, evaluator, seed, min(self.proposals, evaluator.remaining))
        result = evaluator.result
        proposal = result.best_params
        result.extras.update(proposal=proposal.tolist(), proposal_objective=result.best_objective,
                             refined=evaluator.remaining >= step)
        if evaluator.remaining < step:
            return
        settings = {"x0": proposal, **self.inner_settings}
        if self.refine == "cmaes":
            settings.setdefault("sigma0", self.sigma0)
        make(self.refine, **settings)._search(env, evaluator, seed)
