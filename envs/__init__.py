"""MJX environments with Brax's `Env` interface.

env = envs.make("hopper")                       # or halfcheetah, halfcheetah_flip, ohob_cube
train_env = envs.wrap_for_training(env, 1000)   # resampling auto-reset, batched
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from brax import envs as brax_envs
from brax.envs.base import Env

from envs.base import MjxEnv, ResampleAutoReset, solver_caps, wrap_for_training

# jaxlib 0.10.2's CPU runtime never completes a Hopper or HalfCheetah step above this batch (2048
# runs, 4096 hangs with every thread idle) unless XLA_FLAGS holds this flag, which in turn slows
# small batches (Hopper batch 4: 1,337 -> 872 steps/s); DEVELOPING.md, "Known problem".
CPU_LARGE_BATCH = 2048
CPU_LARGE_BATCH_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

# name -> "module:Class"; imported lazily so `import envs` stays cheap.
_REGISTRY: dict[str, str] = {
    "hopper": "envs.hopper:Hopper",
    "halfcheetah": "envs.half_cheetah:HalfCheetah",
    "halfcheetah_flip": "envs.half_cheetah:HalfCheetahFlip",
    "ohob_cube": "envs.ohob_cube:OHOBCube",
    "point_mass": "envs.toy:PointMass",
}


def names() -> list[str]:
    """The registered environment names."""
    return sorted(_REGISTRY)


def env_class(name: str) -> type[Env]:
    """The class registered under `name`; raises ValueError listing valid names."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid: {', '.join(names())}")
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, **options: Any) -> Env:
    """Builds the environment `name` with keyword `options`.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
        TypeError: an option the environment does not take (the message lists the valid ones).
    """
    cls = env_class(name)
    params = inspect.signature(cls.__init__).parameters
    valid = {k: p.default for k, p in params.items() if k != "self"}
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise TypeError(
            f"environment {name!r} got unknown option(s) {unknown}; valid: {sorted(valid)}"
        )
    return cls(**options)


def _register_with_brax() -> None:
    for name in _REGISTRY:
        brax_envs.register_environment(name, lambda _n=name, **kw: make(_n, **kw))


_register_with_brax()

__all__ = [
    "MjxEnv",
    "ResampleAutoReset",
    "env_class",
    "make",
    "names",
    "solver_caps",
    "wrap_for_training",
]
