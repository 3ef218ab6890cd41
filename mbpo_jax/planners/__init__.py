"""Model-predictive control with a dynamics model: random shooting, PETS, PDDM, POPLIN, MB-MF.

    model = planners.true_model(env)                       # or planners.ensemble_model(...)
    planner = planners.make("pets", model, obs_size, action_size, horizon=10)
    state = planner.init(key)
    action, state, info = planner.plan(state, model_params, obs, key)

All planners are frozen dataclasses `(config, model, action_size)` with pure jitted methods;
their state (`PlannerState`) carries the warm start and, for POPLIN, the policy network.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from mbpo_jax.planners.cem import CEM, CEMConfig
from mbpo_jax.planners.common import (
    CEMStats,
    PlanInfo,
    Planner,
    PlannerState,
    PlanningModel,
    rollout,
    score_sequences,
    true_model,
)
from mbpo_jax.planners.ensemble import PROPAGATIONS, ensemble_model
from mbpo_jax.planners.mppi import MPPI, MPPIConfig
from mbpo_jax.planners.poplin import POPLIN, POPLINConfig
from mbpo_jax.planners.shooting import RandomShooting, ShootingConfig

# name -> (planner class, config class, fixed config fields)
_REGISTRY: dict[str, tuple[type, type, dict[str, Any]]] = {
    "random_shooting": (RandomShooting, ShootingConfig, {}),
    "pets": (CEM, CEMConfig, {}),
    "pddm": (MPPI, MPPIConfig, {}),
    "poplin_a_init": (POPLIN, POPLINConfig, {"variant": "a_init"}),
    "poplin_a_replan": (POPLIN, POPLINConfig, {"variant": "a_replan"}),
    "poplin_p": (POPLIN, POPLINConfig, {"variant": "p_uni"}),
    "poplin_p_sep": (POPLIN, POPLINConfig, {"variant": "p_sep"}),
}


def names() -> list[str]:
    """Registered planner names."""
    return sorted(_REGISTRY)


def config_class(name: str) -> type:
    """The config dataclass of planner `name`."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; valid: {', '.join(names())}")
    return _REGISTRY[name][1]


def make(
    name: str, model: PlanningModel, obs_size: int, action_size: int, **overrides: Any
) -> Planner:
    """Builds planner `name` with its default config updated by `overrides`.

    Raises:
        ValueError: unknown planner name, or an invalid config value.
        TypeError: an override that is not a field of the planner's config.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; valid: {', '.join(names())}")
    cls, cfg_cls, fixed = _REGISTRY[name]
    fields = {f.name for f in dataclasses.fields(cfg_cls)} - set(fixed)
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise TypeError(
            f"planner {name!r} got unknown option(s) {unknown}; valid: {sorted(fields)}"
        )
    config = cfg_cls(**{**overrides, **fixed})
    if cls is POPLIN:
        return POPLIN(config, model, action_size, obs_size=obs_size)
    return cls(config, model, action_size)


__all__ = [
    "CEM",
    "MPPI",
    "POPLIN",
    "PROPAGATIONS",
    "CEMConfig",
    "CEMStats",
    "MPPIConfig",
    "POPLINConfig",
    "PlanInfo",
    "Planner",
    "PlannerState",
    "PlanningModel",
    "RandomShooting",
    "ShootingConfig",
    "config_class",
    "ensemble_model",
    "make",
    "names",
    "rollout",
    "score_sequences",
    "true_model",
]
