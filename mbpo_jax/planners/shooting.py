"""Random-shooting MPC (Nagabandi et al. 2018, sec. IV-B; OHOB paper sec. 2.3, eq. 6)."""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from mbpo_jax.planners.common import (
    ACTION_HIGH,
    ACTION_LOW,
    PlanInfo,
    Planner,
    PlannerState,
    PRNGKey,
    score_sequences,
    single_stats,
)


@dataclasses.dataclass(frozen=True)
class ShootingConfig:
    """Random shooting: K uniform action sequences of horizon H, keep the best.

    Attributes:
        horizon: H, planning horizon (steps).
        population: K, number of random sequences per control step.
        num_particles: P, model samples per sequence (1 for a deterministic model; with an
            ensemble, P > 1 averages the return over sampled members).
        discount: per-step discount of the predicted reward.
    """

    horizon: int = 15
    population: int = 1000
    num_particles: int = 1
    discount: float = 1.0

    def validate(self) -> None:
        for name in ("horizon", "population", "num_particles"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"ShootingConfig.{name} must be positive, got {getattr(self, name)}"
                )
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"ShootingConfig.discount must be in (0, 1], got {self.discount}")


@dataclasses.dataclass(frozen=True)
class RandomShooting(Planner):
    """Random-shooting MPC: A* = argmax_k sum_t r(s_t^k, a_t^k) over K uniform sequences
    (OHOB paper eq. 6); execute the first action of A*, replan next step. No warm start."""

    @partial(jax.jit, static_argnums=0)
    def plan(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, PlannerState, PlanInfo]:
        """One control step.

        Args:
            state: planner state (unused beyond being returned).
            params: model parameters.
            obs: [O] current observation.
            key: PRNG key.

        Returns:
            action [A], the unchanged state, PlanInfo.
        """
        c = self.config
        k_act, k_model = jax.random.split(key)
        seqs = jax.random.uniform(
            k_act,
            (c.population, c.horizon, self.action_size),
            minval=ACTION_LOW,
            maxval=ACTION_HIGH,
        )
        ret = score_sequences(self.model, params, obs, seqs, k_model, c.num_particles, c.discount)
        best = jnp.argmax(ret)
        state = state.replace(mean=seqs[best])
        return (
            seqs[best, 0],
            state,
            PlanInfo(predicted_return=ret[best], stats=single_stats(ret[best])),
        )
