"""PETS: CEM over action sequences with trajectory sampling (Chua et al. 2018).

The particles' propagation (TS-1: a random elite per particle and step; TS-inf: one member
per particle for the whole horizon) is a property of the planning model's dynamics function,
see `planners.ensemble`; the planner only gives each row its particle index.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from mbpo_jax.planners.common import (
    CEMStats,
    PlanInfo,
    Planner,
    PlannerState,
    PRNGKey,
    cem_refit,
    score_sequences,
    shift,
    truncated_gaussian,
)


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """CEM / PETS hyperparameters (defaults: PETS' HalfCheetah settings, Chua et al. 2018,
    appendix: popsize 500, 50 elites, 5 iterations, alpha 0.1, 20 particles, H = 30).

    Attributes:
        horizon: H, planning horizon.
        population: N, sequences sampled per iteration.
        num_elites: number of best sequences the distribution is refitted to.
        iterations: CEM iterations per control step.
        num_particles: P, particles per sequence (trajectory sampling).
        alpha: momentum, weight kept on the previous mean/variance in each refit.
        init_std: initial standard deviation of every action (PETS: (ub - lb) / 4 = 0.5).
        discount: per-step discount of the predicted reward.
    """

    horizon: int = 30
    population: int = 500
    num_elites: int = 50
    iterations: int = 5
    num_particles: int = 20
    alpha: float = 0.1
    init_std: float = 0.5
    discount: float = 1.0

    def validate(self) -> None:
        for name in ("horizon", "population", "num_elites", "iterations", "num_particles"):
            if getattr(self, name) <= 0:
                raise ValueError(f"CEMConfig.{name} must be positive, got {getattr(self, name)}")
        if self.num_elites > self.population:
            raise ValueError(
                f"CEMConfig.num_elites ({self.num_elites}) exceeds population ({self.population})"
            )
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"CEMConfig.alpha must be in [0, 1), got {self.alpha}")
        if self.init_std <= 0:
            raise ValueError(f"CEMConfig.init_std must be positive, got {self.init_std}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"CEMConfig.discount must be in (0, 1], got {self.discount}")


def cem_search(
    score_fn,
    mean: jax.Array,
    var: jax.Array,
    key: PRNGKey,
    population: int,
    num_elites: int,
    iterations: int,
    alpha: float,
    bounded: bool,
) -> tuple[jax.Array, jax.Array, CEMStats]:
    """Iterated CEM as one `lax.scan` (PETS, POPLIN eq. 5-6).

    Args:
        score_fn: `(samples [N, ...], key) -> returns [N]`.
        mean: [...] initial mean.
        var: [...] initial variance.
        key: PRNG key.
        population: N.
        num_elites: elites per refit.
        iterations: number of refits.
        alpha: momentum.
        bounded: samples are actions and must stay inside [-1, 1].

    Returns:
        (final mean, final variance, CEMStats stacked over iterations).
    """

    def it(carry, k):
        m, v = carry
        k_s, k_m = jax.random.split(k)
        samples = truncated_gaussian(k_s, m, v, (population,), bounded)
        ret = score_fn(samples, k_m)
        m2, v2, elite_ret = cem_refit(m, v, samples, ret, num_elites, alpha)
        stats = CEMStats(
            std=jnp.sqrt(v).mean(), elite_return=elite_ret.mean(), best_return=ret.max()
        )
        return (m2, v2), stats

    (mean, var), stats = jax.lax.scan(it, (mean, var), jax.random.split(key, iterations))
    return mean, var, stats


@dataclasses.dataclass(frozen=True)
class CEM(Planner):
    """PETS' CEM-MPC: refit a diagonal Gaussian over [H, A] sequences to the elites, execute
    the first action of the final mean, warm-start the next step with the mean shifted by one."""

    @partial(jax.jit, static_argnums=0)
    def plan(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, PlannerState, PlanInfo]:
        """One control step.

        Args:
            state: planner state; `state.mean` [H, A] is the warm start.
            params: model parameters.
            obs: [O] current observation.
            key: PRNG key.

        Returns:
            action [A] (first step of the final mean), the state with the shifted mean,
            PlanInfo (its `stats.std` shows the distribution narrowing over iterations).
        """
        c = self.config
        k_cem, k_eval = jax.random.split(key)
        score = lambda seqs, k: score_sequences(
            self.model, params, obs, seqs, k, c.num_particles, c.discount
        )
        var0 = jnp.full_like(state.mean, c.init_std**2)
        mean, _, stats = cem_search(
            score, state.mean, var0, k_cem, c.population, c.num_elites, c.iterations, c.alpha, True
        )
        pred = score(mean[None], k_eval)[0]
        return mean[0], state.replace(mean=shift(mean)), PlanInfo(pred, stats)
