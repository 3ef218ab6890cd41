"""Model-free SAC agent whose whole training epoch is one compiled function.

    agent = SACAgent(SACAgentConfig(...), envs.make("hopper"))
    state = agent.init(key)                        # includes the random warm-up steps
    state, metrics = agent.train_epoch(state)      # env steps + replay + UTD updates, one jit
    metrics = agent.evaluate(state, key, 10)       # deterministic policy, parallel episodes

    states = jax.vmap(agent.init)(seed_keys)       # a leading seed axis
    states, metrics = jax.vmap(agent.train_epoch)(states)

Each vectorised environment step acts with the stochastic policy in `num_envs` environments
(`envs.wrap_for_training`: time limit and resampling auto-reset), writes the `num_envs`
transitions into the replay buffer (the true final observation at an episode end, terminal only
for terminations, not for truncations), then takes `updates_per_step` SAC gradient steps on
batches drawn uniformly from the buffer (Haarnoja et al. 2018b, Alg. 1).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

from envs import wrap_for_training
from mbpo_jax import replay
from mbpo_jax.evaluation import run_episodes
from mbpo_jax.sac import SAC, SACConfig, SACState
from mbpo_jax.types import PRNGKey, Transition


@dataclasses.dataclass(frozen=True)
class SACAgentConfig:
    """Configuration of the model-free SAC agent.

    Attributes:
        num_envs: parallel training environments N.
        replay_capacity: rows of the replay buffer.
        steps_per_epoch: vectorised environment steps per `train_epoch` (N transitions each).
        updates_per_step: gradient updates per vectorised environment step; the update-to-data
            ratio per transition is updates_per_step / num_envs.
        warmup_steps: vectorised steps with uniform random actions, taken by `init`.
        episode_length: time limit of training and evaluation episodes.
        eval_episodes: default number of parallel evaluation episodes.
        sac: SAC hyperparameters (its batch_size is the batch of every update).
    """

    # structure
    num_envs: int = 1
    replay_capacity: int = 1_000_000
    steps_per_epoch: int = 1000
    updates_per_step: int = 1
    warmup_steps: int = 5000
    episode_length: int = 1000
    eval_episodes: int = 10
    # numbers
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)

    def validate(self) -> SACAgentConfig:
        """Raises ValueError naming the first invalid field; returns self."""
        for name in ("num_envs", "replay_capacity", "steps_per_epoch", "episode_length"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.updates_per_step < 0:
            raise ValueError(f"updates_per_step must be >= 0, got {self.updates_per_step}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.eval_episodes <= 0:
            raise ValueError(f"eval_episodes must be positive, got {self.eval_episodes}")
        if self.num_envs > self.replay_capacity:
            raise ValueError(
                f"replay_capacity ({self.replay_capacity}) must hold one step of num_envs "
                f"({self.num_envs})"
            )
        self.sac.validate()
        return self


@struct.dataclass
class SACAgentState:
    """Everything the agent changes.

    Attributes:
        sac: SACState.
        env_state: batched Brax State of the training environments [N, ...].
        buffer: replay buffer of real transitions.
        episode_return: [N] return so far of the running episodes.
        key: PRNG key of the next epoch.
        env_steps: int32, transitions collected so far (warm-up included).
        epoch: int32, epochs trained.
    """

    sac: SACState
    env_state: Any
    buffer: replay.ReplayBuffer
    episode_return: jax.Array
    key: jax.Array
    env_steps: jax.Array
    epoch: jax.Array


@dataclasses.dataclass(frozen=True)
class SACAgent:
    """Model-free SAC on an `envs` environment, compiled end to end.

    Attributes:
        config: SACAgentConfig (validated on construction).
        env: unbatched environment from `envs.make`.
    """

    config: SACAgentConfig
    env: Env

    def __post_init__(self):
        self.config.validate()

    @functools.cached_property
    def train_env(self) -> Env:
        return wrap_for_training(self.env, self.config.episode_length)

    @functools.cached_property
    def sac(self) -> SAC:
        return SAC(self.config.sac, self.env.observation_size, self.env.action_size)

    def _example(self) -> Transition:
        o, a = self.env.observation_size, self.env.action_size
        z = jnp.float32(0)
        return Transition(jnp.zeros(o), jnp.zeros(a), z, jnp.zeros(o), z)

    def _env_step(self, policy_params, env_state, buffer, ep_return, key, random: bool):
        """One vectorised step: act, step, store. Returns the new carry and episode stats."""
        n, a = self.config.num_envs, self.env.action_size
        if random:
            action = jax.random.uniform(key, (n, a), minval=-1.0, maxval=1.0)
        else:
            action = self.sac.act(policy_params, env_state.obs, key)
        nxt = self.train_env.step(env_state, action)
        truncation = nxt.info["truncation"]
        transition = Transition(
            obs=env_state.obs,
            action=action,
            reward=nxt.reward,
            next_obs=nxt.info["final_obs"],  # not the auto-reset observation
            terminal=nxt.done * (1.0 - truncation),  # time limits keep bootstrapping
        )
        buffer = replay.insert(buffer, transition)
        ep_return = ep_return + nxt.reward
        done = nxt.done.astype(bool)
        stats = (jnp.sum(jnp.where(done, ep_return, 0.0)), jnp.sum(done))
        return nxt, buffer, jnp.where(done, 0.0, ep_return), stats

    @functools.partial(jax.jit, static_argnums=0)
    def init(self, key: PRNGKey) -> SACAgentState:
        """Fresh agent: SAC init, environment reset, `warmup_steps` random steps in the buffer.

        Args:
            key: PRNG key.

        Returns:
            SACAgentState.
        """
        c = self.config
        k_sac, k_env, k_warm, k_next = jax.random.split(key, 4)
        sac_state = self.sac.init(k_sac)
        env_state = self.train_env.reset(jax.random.split(k_env, c.num_envs))
        buffer = replay.init(self._example(), c.replay_capacity)
        ep_return = jnp.zeros(c.num_envs)

        def body(carry, k):
            env_state, buffer, ep_return = carry
            env_state, buffer, ep_return, _ = self._env_step(
                sac_state.policy_params, env_state, buffer, ep_return, k, random=True
            )
            return (env_state, buffer, ep_return), None

        if c.warmup_steps > 0:
            (env_state, buffer, ep_return), _ = jax.lax.scan(
                body, (env_state, buffer, ep_return), jax.random.split(k_warm, c.warmup_steps)
            )
        return SACAgentState(
            sac=sac_state,
            env_state=env_state,
            buffer=buffer,
            episode_return=ep_return,
            key=k_next,
            env_steps=jnp.int32(c.warmup_steps * c.num_envs),
            epoch=jnp.int32(0),
        )

    @functools.partial(jax.jit, static_argnums=0)
    def train_epoch(self, state: SACAgentState) -> tuple[SACAgentState, dict[str, jax.Array]]:
        """`steps_per_epoch` vectorised env steps, each followed by `updates_per_step` updates.

        Args:
            state: SACAgentState.

        Returns:
            (new state, metrics): SAC losses averaged over the epoch, `train_return` (mean
            return of the training episodes that ended in this epoch, NaN if none),
            `train_episodes`, `env_steps`.
        """
        c = self.config
        g, b = c.updates_per_step, c.sac.batch_size
        key, k_epoch = jax.random.split(state.key)

        def body(carry, k):
            sac_state, env_state, buffer, ep_return = carry
            k_act, k_sample, k_update = jax.random.split(k, 3)
            env_state, buffer, ep_return, stats = self._env_step(
                sac_state.policy_params, env_state, buffer, ep_return, k_act, random=False
            )
            if g > 0:
                batch = replay.sample(buffer, k_sample, g * b)
                batches = jax.tree.map(lambda x: x.reshape((g, b, *x.shape[1:])), batch)
                sac_state, metrics = self.sac.update_many(sac_state, batches, k_update)
            else:
                metrics = {}
            return (sac_state, env_state, buffer, ep_return), (metrics, stats)

        carry = (state.sac, state.env_state, state.buffer, state.episode_return)
        (sac_state, env_state, buffer, ep_return), (metrics, (ret_sum, n_done)) = jax.lax.scan(
            body, carry, jax.random.split(k_epoch, c.steps_per_epoch)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        episodes = jnp.sum(n_done)
        metrics["train_return"] = jnp.where(
            episodes > 0, jnp.sum(ret_sum) / jnp.maximum(episodes, 1), jnp.nan
        )
        metrics["train_episodes"] = episodes
        env_steps = state.env_steps + c.steps_per_epoch * c.num_envs
        metrics["env_steps"] = env_steps
        new_state = SACAgentState(
            sac=sac_state,
            env_state=env_state,
            buffer=buffer,
            episode_return=ep_return,
            key=key,
            env_steps=env_steps,
            epoch=state.epoch + 1,
        )
        return new_state, metrics

    @functools.partial(jax.jit, static_argnums=(0, 3))
    def evaluate(
        self, state: SACAgentState, key: PRNGKey, num_episodes: int | None = None
    ) -> dict[str, jax.Array]:
        """Deterministic-policy returns of parallel episodes (undiscounted, episode_length cap).

        Args:
            state: SACAgentState.
            key: PRNG key of the initial states.
            num_episodes: static; defaults to config.eval_episodes.

        Returns:
            {"return": mean, "return_std": std, "returns": [num_episodes], "length": mean
            episode length} (`evaluation.run_episodes`).
        """
        n = self.config.eval_episodes if num_episodes is None else num_episodes
        params = state.sac.policy_params

        def policy(obs, k):
            return self.sac.act(params, obs, k, deterministic=True)

        k_reset, k_act = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, n)
        ep = run_episodes(self.env, policy, reset_keys, k_act, self.config.episode_length)
        return {
            "return": jnp.mean(ep.returns),
            "return_std": jnp.std(ep.returns),
            "returns": ep.returns,
            "length": jnp.mean(ep.lengths),
        }
