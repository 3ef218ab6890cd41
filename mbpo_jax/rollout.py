"""Branched model rollouts (MBPO, Janner et al. 2019, Algorithm 2 lines 6-9).

Start states are drawn uniformly from D_env; each is rolled out k steps through the ensemble with
the current policy, a random elite per sample (TS-1), rewards from the model, stopping where the
environment's `termination_fn` says the episode would end. Every transition goes into D_model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbpo_jax import replay
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleState
from mbpo_jax.replay import ReplayBuffer
from mbpo_jax.sac import SAC
from mbpo_jax.types import Transition

TerminationFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class RolloutMetrics(NamedTuple):
    """Scalars describing one batch of branched rollouts."""

    length: jax.Array  # k used
    mean_reward: jax.Array  # mean model reward over inserted transitions
    terminated: jax.Array  # fraction of rollouts that terminated before k
    inserted: jax.Array  # transitions written into D_model


def rollout_length(schedule: tuple[int, int, int, int], epoch: jax.Array) -> jax.Array:
    """MBPO's truncated linear rollout-length schedule.

    k = min_k + clip((epoch - start) / (end - start), 0, 1) * (max_k - min_k), floored, as in the
    MBPO code's `set_rollout_length`. Traced in `epoch`, so a changing k never recompiles.

    Args:
        schedule: (start epoch, end epoch, min k, max k).
        epoch: int scalar, epochs since learning started.

    Returns:
        int32 scalar k.
    """
    start, end, k_min, k_max = schedule
    span = max(end - start, 1)
    frac = jnp.clip((epoch - start) / span, 0.0, 1.0)
    return jnp.floor(k_min + frac * (k_max - k_min)).astype(jnp.int32)


def branched_rollout(
    model: DynamicsEnsemble,
    model_state: EnsembleState,
    sac: SAC,
    policy_params: object,
    env_buffer: ReplayBuffer,
    model_buffer: ReplayBuffer,
    termination_fn: TerminationFn,
    key: jax.Array,
    *,
    batch_size: int,
    length: jax.Array,
    mode: str = "random_elite",
    reward_fn: RewardFn | None = None,
) -> tuple[ReplayBuffer, RolloutMetrics]:
    """Runs `batch_size` k-step rollouts from D_env states and writes them into D_model.

    A `lax.while_loop` over the traced k: the cost grows with k, the program does not change.

    Args:
        model, model_state: the ensemble and its state.
        sac, policy_params: the policy that acts in the model (stochastic, as in MBPO).
        env_buffer: D_env, source of start states.
        model_buffer: D_model, destination.
        termination_fn: the environment's obs-space termination function.
        key: PRNG key.
        batch_size: static number of rollouts.
        length: int32 scalar k.
        mode: static ensemble step mode: "random_elite" (an independent elite per sample, as
            in MBPO's code) or "stratified_elite" (equal random shares, one pass per sample).
        reward_fn: the environment's obs-space reward function (obs, action, next_obs) [N],
            which rewards the imagined steps in place of a learnt reward; required by an
            ensemble that does not learn one (`EnsembleConfig.learn_reward=False`).

    Returns:
        The updated D_model and RolloutMetrics.
    """
    if reward_fn is None and not model.config.learn_reward:
        raise ValueError("the ensemble learns no reward (learn_reward=False): pass reward_fn")
    key_start, key_loop = jax.random.split(key)
    obs = replay.sample(env_buffer, key_start, batch_size).obs
    alive = jnp.ones((batch_size,), bool)

    # The trip count is k alone, with no early exit when every rollout has terminated
    # (`alive` already masks the inserts): under the seed vmap a per-seed predicate would turn
    # the body into a select between old and new carries, copying all of D_model every step.
    def cond(carry):
        return carry[0] < length

    def body(carry):
        i, obs, alive, buf, key, reward_sum, count = carry
        key, key_act, key_model = jax.random.split(key, 3)
        action = sac.act(policy_params, obs, key_act, False)
        next_obs, reward = model.step(model_state, obs, action, key_model, mode=mode)
        if reward_fn is not None:
            reward = reward_fn(obs, action, next_obs)
        done = termination_fn(obs, action, next_obs)
        batch = Transition(obs, action, reward, next_obs, done.astype(jnp.float32))
        buf = replay.insert(buf, batch, alive)
        reward_sum = reward_sum + jnp.sum(jnp.where(alive, reward, 0.0))
        count = count + jnp.sum(alive)
        return i + 1, next_obs, alive & ~done, buf, key, reward_sum, count

    carry = (jnp.int32(0), obs, alive, model_buffer, key_loop, jnp.float32(0), jnp.int32(0))
    _, _, alive, model_buffer, _, reward_sum, count = jax.lax.while_loop(cond, body, carry)
    metrics = RolloutMetrics(
        length=length,
        mean_reward=reward_sum / jnp.maximum(count, 1),
        terminated=1.0 - jnp.mean(alive),
        inserted=count,
    )
    return model_buffer, metrics
