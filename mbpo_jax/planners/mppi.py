"""PDDM: MPPI with filtered noise and reward-weighted refinement (Nagabandi et al. 2019).

Survey (003) section "Deep Dynamics Models for Learning Dexterous Manipulation":
    u_t^i ~ N(0, sigma^2 I),   n_t^i = beta u_t^i + (1 - beta) n_{t-1}^i,  n_{t<0} = 0
    a_t^i = mu_t + n_t^i
    mu_t = sum_k exp(gamma R_k) a_t^(k) / sum_j exp(gamma R_j)
    then execute mu_0 and shift: mu_i = mu_{i+1}, mu_{H-1} = mu_init (0).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from mbpo_jax.planners.common import (
    ACTION_HIGH,
    ACTION_LOW,
    CEMStats,
    PlanInfo,
    Planner,
    PlannerState,
    PRNGKey,
    score_sequences,
    shift,
)


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """PDDM hyperparameters.

    The survey gives PDDM's equations but no values. Defaults: N = 700 samples and H = 7 as in
    PDDM's dexterous-manipulation runs, gamma = 10 (reward weighting), beta = 0.7 (filter
    coefficient), sigma = 0.9 (noise magnitude, the released code's `mppi_mag_noise`); gamma
    depends on the reward scale of the task and is worth sweeping (PDDM's ablation does).

    Attributes:
        horizon: H.
        population: N, noisy sequences per iteration.
        iterations: refinement iterations per control step (PDDM: 1).
        num_particles: P, particles per sequence (ensemble members averaged as in PDDM).
        beta: filter coefficient in (0, 1]; 1 is white noise, small is strongly correlated.
        gamma: reward-weighting inverse temperature (> 0); large approaches argmax.
        sigma: standard deviation of the unfiltered noise u.
        discount: per-step discount of the predicted reward.
    """

    horizon: int = 7
    population: int = 700
    iterations: int = 1
    num_particles: int = 1
    beta: float = 0.7
    gamma: float = 10.0
    sigma: float = 0.9
    discount: float = 1.0

    def validate(self) -> None:
        for name in ("horizon", "population", "iterations", "num_particles"):
            if getattr(self, name) <= 0:
                raise ValueError(f"MPPIConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 < self.beta <= 1.0:
            raise ValueError(f"MPPIConfig.beta must be in (0, 1], got {self.beta}")
        if self.gamma <= 0:
            raise ValueError(f"MPPIConfig.gamma must be positive, got {self.gamma}")
        if self.sigma <= 0:
            raise ValueError(f"MPPIConfig.sigma must be positive, got {self.sigma}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"MPPIConfig.discount must be in (0, 1], got {self.discount}")


def filtered_noise(key: PRNGKey, shape: tuple[int, int, int], beta: float, sigma: float):
    """PDDM's temporally correlated noise, n_t = beta u_t + (1 - beta) n_{t-1}, n_{-1} = 0.

    Args:
        key: PRNG key.
        shape: (N, H, A).
        beta: filter coefficient.
        sigma: standard deviation of u.

    Returns:
        [N, H, A] filtered noise.
    """
    u = sigma * jax.random.normal(key, shape)

    def f(n_prev, u_t):
        n_t = beta * u_t + (1.0 - beta) * n_prev
        return n_t, n_t

    _, n = jax.lax.scan(f, jnp.zeros((shape[0], shape[2])), jnp.swapaxes(u, 0, 1))
    return jnp.swapaxes(n, 0, 1)


def mppi_weights(returns: jax.Array, gamma: float) -> jax.Array:
    """Reward weights exp(gamma R_k) / sum_j exp(gamma R_j), computed stably (softmax).

    Args:
        returns: [N] predicted returns (-inf for a diverged sample gets weight 0).
        gamma: inverse temperature.

    Returns:
        [N] non-negative weights summing to one.
    """
    return jax.nn.softmax(gamma * returns)


@dataclasses.dataclass(frozen=True)
class MPPI(Planner):
    """PDDM's MPPI-MPC; `state.mean` [H, A] is the control sequence mu, shifted each step."""

    @partial(jax.jit, static_argnums=0)
    def plan(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, PlannerState, PlanInfo]:
        """One control step.

        Args:
            state: planner state; `state.mean` [H, A] is mu from the previous step (shifted).
            params: model parameters.
            obs: [O] current observation.
            key: PRNG key.

        Returns:
            action mu_0 [A], the state with the shifted mu, PlanInfo (`stats.std` holds the
            weighted standard deviation of the samples around the new mean; `stats.elite_return`
            the weighted mean return).
        """
        c = self.config
        shape = (c.population, c.horizon, self.action_size)

        def it(mu, k):
            k_n, k_m = jax.random.split(k)
            seqs = jnp.clip(
                mu + filtered_noise(k_n, shape, c.beta, c.sigma), ACTION_LOW, ACTION_HIGH
            )
            ret = score_sequences(self.model, params, obs, seqs, k_m, c.num_particles, c.discount)
            w = mppi_weights(ret, c.gamma)
            mu2 = jnp.einsum("n,nha->ha", w, seqs)
            spread = jnp.sqrt(jnp.einsum("n,nha->ha", w, jnp.square(seqs - mu2))).mean()
            return mu2, CEMStats(std=spread, elite_return=w @ ret, best_return=ret.max())

        k_it, k_eval = jax.random.split(key)
        mu, stats = jax.lax.scan(it, state.mean, jax.random.split(k_it, c.iterations))
        pred = score_sequences(self.model, params, obs, mu[None], k_eval, c.num_particles)[0]
        return mu[0], state.replace(mean=shift(mu)), PlanInfo(pred, stats)
