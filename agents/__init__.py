"""Search agents that drive the lftgym falsification environments.

``agents.make(name, **settings)`` builds an agent (``name`` may carry settings:
``"policy:path=runs/lti"``, :func:`parse_spec`); ``agent.run(env, budget, seed)`` returns a
:class:`~agents.base.FalsificationResult`. Agents import their heavy dependencies (Optuna,
stable-baselines3) only when they are made.
"""

from __future__ import annotations

import inspect
from importlib import import_module

from agents.base import Agent, BudgetExceeded, CountingEvaluator, Evaluation, FalsificationResult
from lftgym.envs import specs
from lftgym.errors import ConfigError, LftgymError

_REGISTRY: dict[str, tuple[str, str, dict]] = {
    "monte-carlo": ("agents.monte_carlo", "MonteCarlo", {}),
    "quasi-random": ("agents.monte_carlo", "QuasiRandom", {}),
    "cmaes": ("agents.cmaes", "CmaEs", {}),
    "optuna-cmaes": ("agents.optuna_cmaes", "OptunaCmaEs", {}),
    "staliro-sa": ("agents.staliro", "SimulatedAnnealing", {}),
    "staliro-ce": ("agents.staliro", "CrossEntropy", {}),
    "ppo": ("agents.rl", "RLAgent", {"algo": "ppo"}),
    "sac": ("agents.rl", "RLAgent", {"algo": "sac"}),
    "td3": ("agents.rl", "RLAgent", {"algo": "td3"}),
    "psy-uniform": ("agents.psytaliro", "PsyTaliro", {"optimizer": "uniform-random"}),
    "psy-annealing": ("agents.psytaliro", "PsyTaliro", {"optimizer": "dual-annealing"}),
    "power": ("agents.power", "PowerIteration", {}),
    "gradient": ("agents.gradient", "GradientAscent", {}),
    "seeded": ("agents.seeding", "Seeded", {}),
    "policy": ("agents.policy", "PolicyAgent", {}),
    "policy+power": ("agents.policy", "RefinedPolicy", {"refine": "power"}),
    "policy+gradient": ("agents.policy", "RefinedPolicy", {"refine": "gradient"}),
    "policy+cmaes": ("agents.policy", "RefinedPolicy", {"refine": "cmaes"}),
}

NAMES: tuple[str, ...] = tuple(_REGISTRY)


def parse_spec(spec: str) -> tuple[str, dict]:
    """``"name"`` or ``"name:key=value,key=value"`` -> ``(name, settings)``
    (:func:`lftgym.envs.specs.parse_spec`: values as Python literals, else strings).

    Raises
    ------
    ConfigError
        For an unknown agent name or an item that does not read ``key=value``.
    """
    name, settings = specs.parse_spec(spec, "agent")
    if name not in _REGISTRY:
        raise ConfigError(f"unknown agent {name!r}; known agents: {', '.join(NAMES)}")
    return name, settings


def check_spec(spec: str, key: str = "agent") -> str:
    """``spec`` if it names an agent that can be made with its settings, else a ConfigError
    naming ``key`` (for settings files: ``check_spec(config.error_gain.agent, "error_gain.agent")``;
    a saved policy's folder is read here, so a wrong path is refused before anything runs)."""
    try:
        make(spec)
    except ConfigError as exc:
        raise ConfigError(f"{key}: {exc}") from None
    return spec


def make(name: str, **settings) -> Agent:
    """Build the agent registered as ``name`` with keyword ``settings``.

    Parameters
    ----------
    name : str
        One of :data:`NAMES`, optionally with settings (``"name:key=value,..."``,
        :func:`parse_spec`; ``settings`` override them): ``monte-carlo``, ``quasi-random``,
        ``cmaes``, ``optuna-cmaes`` (Optuna's own CmaEsSampler, the reference for ``cmaes``),
        ``staliro-sa``, ``staliro-ce``, ``ppo``, ``sac``, ``td3``; with the optional extra
        ``psytaliro``: ``psy-uniform``, ``psy-annealing``; on envs with exact gradients:
        ``power``, ``gradient``; ``seeded`` (any agent started from a model's worst case);
        ``policy`` (a saved policy, ``path=DIR`` of ``lftgym train``) and ``policy+power``,
        ``policy+gradient``, ``policy+cmaes`` (its proposal refined by a local method).
    **settings
        Keyword arguments of the agent's constructor.

    Raises
    ------
    ConfigError
        For an unknown agent or setting, or a setting that its constructor refuses (a wrong type
        inside the constructor included): one line naming the agent and the setting.
    """
    if isinstance(name, str) and ":" in name:
        name, parsed = parse_spec(name)
        settings = {**parsed, **settings}
    if name not in _REGISTRY:
        raise ConfigError(f"unknown agent {name!r}; known agents: {', '.join(NAMES)}")
    module, cls_name, fixed = _REGISTRY[name]
    clash = set(fixed) & set(settings)
    if clash:
        raise ConfigError(f"agent {name!r} fixes {sorted(clash)}; use the matching agent name instead")
    cls = getattr(import_module(module), cls_name)
    params = inspect.signature(cls).parameters
    known = [p for p, v in params.items() if p not in fixed and v.kind == v.KEYWORD_ONLY]
    unknown = sorted(set(settings) - set(known))
    if unknown and not any(v.kind == v.VAR_KEYWORD for v in params.values()):
        raise ConfigError(f"agent {name!r} has no setting {', '.join(map(repr, unknown))}; its "
                          f"settings are {', '.join(known)}")
    try:
        return cls(**fixed, **settings)
    except LftgymError:
        raise
    except (TypeError, ValueError, AttributeError) as exc:  # a wrong type the constructor met
        shown = ", ".join(f"{k}={v!r}" for k, v in settings.items())
        raise ConfigError(f"agent {name!r} cannot be made with {shown} ({type(exc).__name__}: "
                          f"{exc}); see help(agents.{module.split('.')[-1]}.{cls_name})") from exc


__all__ = ["Agent", "BudgetExceeded", "CountingEvaluator", "Evaluation", "FalsificationResult",
           "NAMES", "check_spec", "make", "parse_spec"]
