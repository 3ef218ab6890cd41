"""Model-based Active Exploration (MAX; Shyam et al. 2019) as MBPO's initial data.

Paper 001 (section IV-B, Fig. 4) replaces MBPO's first 5k transitions of a random policy with
10k transitions of MAX: every so often the ensemble is fitted to D_env, a fresh SAC agent
learns, in the *exploration MDP* (the ensemble's imagined transitions, rewarded by how much
the members disagree), to reach where the model is uncertain, and that agent then acts in the
real environment. Its data trains the model only; the task policy starts learning afterwards
from model rollouts as in plain MBPO.

The utility of (s, a) is MAX's Jensen-Renyi divergence of order 2 between the members'
Gaussian predictions of the next state (Shyam et al. 2019, section 3.3): the Renyi-2 entropy of
their equal-weight mixture less the members' mean Renyi-2 entropy, closed form for Gaussians.
`MBPO` calls `learn_explorer` at the start of each exploration interval once
`MAXConfig.random_steps` random transitions exist (`MBPOConfig.init_exploration = "max"`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbpo_jax import replay
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleState
from mbpo_jax.replay import ReplayBuffer
from mbpo_jax.rollout import TerminationFn
from mbpo_jax.sac import SAC, SACState
from mbpo_jax.types import Transition


@dataclass(frozen=True)
class MAXConfig:
    """MAX's exploration phase (used when `MBPOConfig.init_exploration == "max"`).

    Structure (static):
        random_steps: transitions of uniform random actions before the first model (a
            multiple of `MBPOConfig.model_train_freq`); MAX needs data to fit a model at all.
        rollout_batch_size: imagined start states drawn from D_env in each round.
        horizon: imagined steps from each start state (a rollout stops where the
            environment's termination function says the episode would end).
        rounds: rounds of (imagined rollouts, SAC updates) each time the explorer is learnt.
        updates_per_round: SAC updates of the explorer after each round's rollouts.
    Numbers:
        normalise_utility: divide the explorer's rewards by the mean utility of the imagined
            transitions so far. A fitted ensemble's members agree closely (utilities of
            1e-3-1e-2 nats), which SAC's entropy bonus would drown; the ratio keeps where the
            members disagree most, and its scale is 1 whatever the model's fit.

    The explorer is a fresh agent of `MBPOConfig.sac`'s configuration every time (MAX learns
    its exploration policy anew for each model), re-learnt every `model_train_freq`
    transitions, after the ensemble's fit on D_env.
    """

    random_steps: int = 1000
    rollout_batch_size: int = 10_000
    horizon: int = 10
    rounds: int = 5
    updates_per_round: int = 200
    normalise_utility: bool = True

    def validate(self, model_train_freq: int, init_exploration_steps: int, capacity: int) -> None:
        """Raises ValueError naming the field that cannot work with the run's settings."""
        for name in ("random_steps", "rollout_batch_size", "horizon", "rounds"):
            if getattr(self, name) <= 0:
                raise ValueError(f"exploration.{name}: must be positive, got {getattr(self, name)}")
        if self.updates_per_round < 0:
            raise ValueError(
                f"exploration.updates_per_round: must be >= 0, got {self.updates_per_round}"
            )
        if self.random_steps % model_train_freq:
            raise ValueError(
                f"exploration.random_steps: {self.random_steps} is not a multiple of "
                f"model_train_freq={model_train_freq}"
            )
        if self.random_steps >= init_exploration_steps:
            raise ValueError(
                f"exploration.random_steps: {self.random_steps} leaves no MAX steps in "
                f"init_exploration_steps={init_exploration_steps}"
            )
        if self.rollout_batch_size > capacity:
            raise ValueError(
                f"exploration.rollout_batch_size: {self.rollout_batch_size} exceeds the model "
                f"buffer's capacity {capacity}, which holds the imagined transitions"
            )


class ExplorerMetrics(NamedTuple):
    """Scalars of one `learn_explorer` call (means over its rounds)."""

    utility: jax.Array  # mean utility of the imagined transitions
    terminated: jax.Array  # fraction of imagined rollouts that terminated before the horizon
    critic_loss: jax.Array  # the explorer's last round's SAC critic loss


def jensen_renyi_divergence(mean: jax.Array, logvar: jax.Array) -> jax.Array:
    """MAX's utility: the Jensen-Renyi divergence of order 2 of M diagonal Gaussians.

    D = H2(1/M sum_i N_i) - 1/M sum_i H2(N_i), with H2(p) = -log int p^2 (Shyam et al. 2019,
    eq. 9-11). For Gaussians int N_i N_j = N(mu_i - mu_j; 0, S_i + S_j) and H2(N_i) =
    1/2 log det(4 pi S_i). D >= 0, and 0 when the members agree.

    Args:
        mean: [M, ..., D] the members' means.
        logvar: [M, ..., D] their log-variances (finite: a probabilistic ensemble).

    Returns:
        [...] the divergence in nats.
    """
    m = mean.shape[0]
    var = jnp.exp(logvar)
    s = var[:, None] + var[None, :]  # [M, M, ..., D]
    diff = mean[:, None] - mean[None, :]
    log_pair = -0.5 * jnp.sum(jnp.square(diff) / s + jnp.log(2 * math.pi * s), axis=-1)
    pairs = log_pair.reshape(m * m, *log_pair.shape[2:])
    mixture = -(jax.nn.logsumexp(pairs, axis=0) - 2 * math.log(m))
    members = 0.5 * jnp.sum(jnp.log(4 * math.pi) + logvar, axis=-1)  # [M, ...]
    return mixture - jnp.mean(members, axis=0)


def imagine(
    model: DynamicsEnsemble,
    model_state: EnsembleState,
    sac: SAC,
    policy_params: object,
    env_buffer: ReplayBuffer,
    buffer: ReplayBuffer,
    termination_fn: TerminationFn,
    key: jax.Array,
    *,
    batch_size: int,
    horizon: int,
) -> tuple[ReplayBuffer, jax.Array, jax.Array]:
    """Rollouts in the exploration MDP from D_env states, written into `buffer`.

    Each step evaluates all M members at (s, a): the reward is their Jensen-Renyi divergence
    over the next observation, and the next state is a sample of one uniformly random member
    (MAX samples its exploration MDP's transitions from a random model).

    Args:
        model, model_state: the ensemble (probabilistic) and its state.
        sac, policy_params: the explorer, acting stochastically.
        env_buffer: D_env, the start states.
        buffer: where the imagined transitions go.
        termination_fn: the environment's obs-space termination function.
        key: PRNG key.
        batch_size: static number of rollouts; horizon: static steps each.

    Returns:
        (buffer, mean utility of the inserted transitions, fraction terminated early).
    """
    key_start, key_loop = jax.random.split(key)
    obs = replay.sample(env_buffer, key_start, batch_size).obs
    num_obs, members = model.obs_size, model.config.num_members

    def step(carry, key):
        obs, alive, buf, total, count = carry
        key_act, key_member, key_noise = jax.random.split(key, 3)
        action = sac.act(policy_params, obs, key_act, False)
        mean, logvar = model.predict(model_state, obs, action)  # [M, N, T]
        mean, logvar = mean[..., :num_obs], logvar[..., :num_obs]
        utility = jensen_renyi_divergence(mean, logvar)
        pick = jax.random.randint(key_member, (1, batch_size, 1), 0, members)
        mu = jnp.take_along_axis(mean, pick, axis=0)[0]
        std = jnp.exp(0.5 * jnp.take_along_axis(logvar, pick, axis=0)[0])
        next_obs = obs + mu + std * jax.random.normal(key_noise, mu.shape)
        done = termination_fn(obs, action, next_obs)
        terminal = done.astype(jnp.float32)
        buf = replay.insert(buf, Transition(obs, action, utility, next_obs, terminal), alive)
        total = total + jnp.sum(jnp.where(alive, utility, 0.0))
        return (next_obs, alive & ~done, buf, total, count + jnp.sum(alive)), None

    alive = jnp.ones((batch_size,), bool)
    carry = (obs, alive, buffer, jnp.float32(0), jnp.int32(0))
    (_, alive, buffer, total, count), _ = jax.lax.scan(
        step, carry, jax.random.split(key_loop, horizon)
    )
    return buffer, total / jnp.maximum(count, 1), 1.0 - jnp.mean(alive)


def learn_explorer(
    model: DynamicsEnsemble,
    model_state: EnsembleState,
    sac: SAC,
    env_buffer: ReplayBuffer,
    buffer: ReplayBuffer,
    termination_fn: TerminationFn,
    key: jax.Array,
    config: MAXConfig,
) -> tuple[SACState, ReplayBuffer, ExplorerMetrics]:
    """A fresh SAC agent trained in the exploration MDP of `model_state` (MAX, Algorithm 1).

    `buffer` (MBPO's D_model, unused while MBPO explores) is emptied first and holds the
    imagined transitions; it is returned empty again, so none of them reaches the task policy.

    Args:
        model, model_state: the fitted ensemble.
        sac: the agent's configuration (batch size, learning rates, entropy target).
        env_buffer: D_env, the imagined rollouts' start states.
        buffer: scratch buffer for the imagined transitions.
        termination_fn: the environment's obs-space termination function.
        key: PRNG key.
        config: MAXConfig.

    Returns:
        (the explorer's SAC state, the emptied buffer, ExplorerMetrics).
    """
    key_init, key_rounds = jax.random.split(key)
    agent = sac.init(key_init)
    empty = buffer.replace(size=jnp.int32(0), pos=jnp.int32(0))
    updates, batch = config.updates_per_round, sac.config.batch_size

    def one_round(carry, key):
        agent, buf = carry
        key_roll, key_batch, key_update = jax.random.split(key, 3)
        buf, utility, terminated = imagine(
            model,
            model_state,
            sac,
            agent.policy_params,
            env_buffer,
            buf,
            termination_fn,
            key_roll,
            batch_size=config.rollout_batch_size,
            horizon=config.horizon,
        )
        if updates:
            rows = replay.sample(buf, key_batch, updates * batch)
            if config.normalise_utility:
                valid = jnp.arange(buf.capacity) < buf.size
                mean = jnp.sum(jnp.where(valid, buf.data.reward, 0.0)) / jnp.maximum(buf.size, 1)
                rows = rows._replace(reward=rows.reward / jnp.maximum(mean, 1e-12))
            batches = jax.tree.map(lambda x: x.reshape(updates, batch, *x.shape[1:]), rows)
            agent, sac_metrics = sac.update_many(agent, batches, key_update)
            critic_loss = jnp.mean(jnp.asarray(sac_metrics["critic_loss"], jnp.float32))
        else:
            critic_loss = jnp.float32(jnp.nan)
        return (agent, buf), (utility, terminated, critic_loss)

    (agent, _), (utility, terminated, critic_loss) = jax.lax.scan(
        one_round, (agent, empty), jax.random.split(key_rounds, config.rounds)
    )
    metrics = ExplorerMetrics(jnp.mean(utility), jnp.mean(terminated), critic_loss[-1])
    return agent, empty, metrics
