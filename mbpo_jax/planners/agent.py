"""The MBRL loop around a planner: Algorithm 1 of the OHOB paper (004, "Model-Based RL with
On-Policy Data"), as in Nagabandi et al. 2018 and PETS.

    D <- random-policy episodes
    repeat (one `train_epoch` per iteration):
        train f_theta on D                                 (DynamicsEnsemble.fit, one jit)
        for each of `episodes_per_epoch` episodes:         (one lax.scan over the episode)
            a_t = first action of pi_MPC(s_t); execute; add (s_t, a_t, s_{t+1}) to D
        [POPLIN] distil the planner's actions into its policy

Everything per seed is a pure function of an `AgentSeedState`; `train_epoch` is one jit of a
`vmap` over seeds. The planner works on the ensemble through `planners.ensemble_model` (or on
the exact dynamics through `TrueDynamics`, for tests).
"""

from __future__ import annotations

import dataclasses
from functools import cached_property, partial
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from flax import struct

import envs
from mbpo_jax import replay
from mbpo_jax.planners import PlannerState, ensemble_model, make, names, true_model
from mbpo_jax.planners.common import Planner, PlanningModel
from mbpo_jax.types import SEED_AXIS, PRNGKey, Transition


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """One MBRL-with-MPC run.

    Structure (static):
        env: registered environment name.
        env_options: extra `envs.make` options as (name, value) pairs.
        planner: planner name (`planners.names()`).
        planner_options: planner config overrides as (name, value) pairs.
        propagation: "ts1", "tsinf" or "mean" (how particles use the ensemble).
        episode_length: steps per episode (random and MPC).
        init_episodes: random-policy episodes before the first fit (Algorithm 1, line 1).
        episodes_per_epoch: MPC episodes between two model fits (Algorithm 1's R).
        epochs: default number of epochs of a run (the CLI may override).
        replay_capacity: capacity of D (0: all the run's transitions).
        policy_capacity: capacity of the MPC-only buffer POPLIN distils from.
        true_dynamics: plan on the exact dynamics instead of a learned model (toy envs only).
    Components:
        ensemble: `EnsembleConfig` of the learned model (None: its defaults).
    """

    env: str = "ohob_cube"
    env_options: tuple[tuple[str, Any], ...] = ()
    planner: str = "pets"
    planner_options: tuple[tuple[str, Any], ...] = ()
    propagation: str = "ts1"
    episode_length: int = 200
    init_episodes: int = 5
    episodes_per_epoch: int = 1
    epochs: int = 50
    replay_capacity: int = 0
    policy_capacity: int = 50_000
    true_dynamics: bool = False
    ensemble: Any = None

    def validate(self) -> AgentConfig:
        """Raises ValueError naming the first invalid field; returns self."""
        if self.planner not in names():
            raise ValueError(f"planner {self.planner!r} unknown; valid: {', '.join(names())}")
        if self.propagation not in ("ts1", "tsinf", "mean"):
            raise ValueError(f"propagation must be ts1, tsinf or mean, got {self.propagation!r}")
        for name in ("episode_length", "episodes_per_epoch", "epochs", "policy_capacity"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.init_episodes < 0 or self.replay_capacity < 0:
            raise ValueError("init_episodes and replay_capacity must be >= 0")
        if self.init_episodes == 0 and not self.true_dynamics:
            raise ValueError("init_episodes must be >= 1 to fit a model before planning")
        return self

    @property
    def capacity(self) -> int:
        if self.replay_capacity:
            return self.replay_capacity
        return (self.init_episodes + self.epochs * self.episodes_per_epoch) * self.episode_length

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["env_options"] = dict(self.env_options)
        d["planner_options"] = dict(self.planner_options)
        return d


class TrueDynamics:
    """Stand-in for a DynamicsEnsemble that 'learns' nothing: the planner uses the exact
    dynamics (`planners.true_model`); `init`/`fit` keep a dummy state."""

    def init(self, key: PRNGKey) -> jax.Array:
        del key
        return jnp.zeros(())

    def fit(self, state, buffer, key, axis_name=None):
        del buffer, key, axis_name
        return state, {}


@struct.dataclass
class AgentSeedState:
    """Everything one seed's run changes.

    Attributes:
        model: EnsembleState (or the dummy state of `TrueDynamics`).
        planner: PlannerState (warm start, POPLIN's policy).
        buffer: D, all real transitions.
        policy_buffer: the MPC transitions only (POPLIN's distillation data).
        key: PRNG key.
        env_steps: int32, real transitions collected so far.
    """

    model: Any
    planner: PlannerState
    buffer: replay.ReplayBuffer
    policy_buffer: replay.ReplayBuffer
    key: jax.Array
    env_steps: jax.Array


@dataclasses.dataclass(frozen=True)
class MBRLAgent:
    """Algorithm 1 with any planner; hashable and static under jit."""

    config: AgentConfig

    def __post_init__(self):
        self.config.validate()

    # --- components ----------------------------------------------------------------------
    @cached_property
    def env(self) -> Env:
        return envs.make(self.config.env, **dict(self.config.env_options))

    @cached_property
    def dynamics(self) -> Any:
        if self.config.true_dynamics:
            return TrueDynamics()
        from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig

        cfg = self.config.ensemble or EnsembleConfig(learn_reward=False)
        return DynamicsEnsemble(cfg, self.env.observation_size, self.env.action_size)

    @cached_property
    def planning_model(self) -> PlanningModel:
        env = self.env
        if self.config.true_dynamics:
            return true_model(env)
        return ensemble_model(
            self.dynamics, env.reward_fn, env.termination_fn, self.config.propagation
        )

    @cached_property
    def planner(self) -> Planner:
        env = self.env
        return make(
            self.config.planner,
            self.planning_model,
            env.observation_size,
            env.action_size,
            **dict(self.config.planner_options),
        )

    def __hash__(self):
        return hash(self.config)

    def __eq__(self, other):
        return isinstance(other, MBRLAgent) and self.config == other.config

    # --- episodes ------------------------------------------------------------------------
    def run_episode(
        self, model_state: Any, planner_state: PlannerState, key: PRNGKey, random: bool = False
    ) -> tuple[PlannerState, Transition, jax.Array, dict[str, jax.Array]]:
        """One episode as one `lax.scan` of `episode_length` steps.

        Steps after a termination are still computed (static shapes) but masked out.

        Args:
            model_state: the model's state (planning parameters).
            planner_state: the planner's state (reset at the start of the episode).
            key: PRNG key.
            random: static; uniform random actions instead of the planner (Algorithm 1, line 1).

        Returns:
            (planner state, transitions [T, ...], valid bool [T], metrics: return, length,
            mean predicted return of the plans).
        """
        env, planner = self.env, self.planner
        k_reset, k_steps = jax.random.split(key)
        env_state = env.reset(k_reset)
        planner_state = planner.reset(planner_state)

        def step(carry, k):
            es, ps, alive = carry
            if random:
                action = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
                pred = jnp.float32(0)
            else:
                action, ps, info = planner.plan(ps, model_state, es.obs, k)
                pred = info.predicted_return
            nxt = env.step(es, action)
            terminal = nxt.done.astype(jnp.float32)
            tr = Transition(es.obs, action, nxt.reward, nxt.obs, terminal)
            return (nxt, ps, alive * (1.0 - terminal)), (tr, alive > 0, pred)

        init = (env_state, planner_state, jnp.float32(1.0))
        keys = jax.random.split(k_steps, self.config.episode_length)
        (_, planner_state, _), (trans, valid, pred) = jax.lax.scan(step, init, keys)
        length = valid.sum()
        metrics = {
            "return": jnp.sum(jnp.where(valid, trans.reward, 0.0)),
            "length": length.astype(jnp.float32),
            "predicted_return": jnp.sum(jnp.where(valid, pred, 0.0)) / jnp.maximum(length, 1),
        }
        return planner_state, trans, valid, metrics

    # --- init and epochs -----------------------------------------------------------------
    def _init_seed(self, key: PRNGKey) -> AgentSeedState:
        c, env = self.config, self.env
        k_model, k_plan, k_data, key = jax.random.split(key, 4)
        zero_o, zero_a = jnp.zeros(env.observation_size), jnp.zeros(env.action_size)
        example = Transition(zero_o, zero_a, jnp.float32(0), zero_o, jnp.float32(0))
        buffer = replay.init(example, c.capacity)
        pbuf = replay.init(example, min(c.policy_capacity, c.capacity))
        model_state = self.dynamics.init(k_model)
        planner_state = self.planner.init(k_plan, env.observation_size)

        def rand_episode(buf, k):
            _, tr, valid, m = self.run_episode(model_state, planner_state, k, random=True)
            return replay.insert(buf, tr, valid), m["length"]

        buffer, lengths = jax.lax.scan(
            rand_episode, buffer, jax.random.split(k_data, c.init_episodes)
        )
        return AgentSeedState(
            model=model_state,
            planner=planner_state,
            buffer=buffer,
            policy_buffer=pbuf,
            key=key,
            env_steps=lengths.sum().astype(jnp.int32),
        )

    def init(self, seeds: int | list[int] = 1) -> AgentSeedState:
        """States of all seeds (leading [S] axis), after the random-policy episodes.

        Args:
            seeds: number of seeds (0..S-1), or the list of seeds.
        """
        seeds = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))
        return jax.jit(jax.vmap(self._init_seed))(keys)

    def _epoch_seed(self, s: AgentSeedState) -> tuple[AgentSeedState, dict[str, jax.Array]]:
        c, planner = self.config, self.planner
        k_fit, k_eps, k_pol, key = jax.random.split(s.key, 4)
        # under `train_epoch`'s seed vmap: one shared trip count per fit loop, so its predicate
        # is not batched (a batched one selects every carried buffer at each trip)
        model_state, fit_metrics = self.dynamics.fit(s.model, s.buffer, k_fit, SEED_AXIS)

        def episode(carry, k):
            ps, buf, pbuf = carry
            ps, tr, valid, m = self.run_episode(model_state, ps, k)
            return (ps, replay.insert(buf, tr, valid), replay.insert(pbuf, tr, valid)), m

        (ps, buf, pbuf), ep = jax.lax.scan(
            episode,
            (s.planner, s.buffer, s.policy_buffer),
            jax.random.split(k_eps, c.episodes_per_epoch),
        )
        pol_metrics = {}
        if planner.distills:
            ps, pol_metrics = planner.fit_policy(
                ps, pbuf.data.obs, pbuf.data.action, k_pol, count=pbuf.size
            )
        steps = s.env_steps + ep["length"].sum().astype(jnp.int32)
        metrics = {
            "eval/return_mean": ep["return"].mean(),
            "eval/return_std": ep["return"].std(),
            "train/return": ep["return"].mean(),
            "train/episode_length": ep["length"].mean(),
            "plan/predicted_return": ep["predicted_return"].mean(),
            "buffer/env_size": buf.size.astype(jnp.float32),
            "env_steps": steps.astype(jnp.float32),
            **{f"model/{k}": jnp.mean(v) for k, v in fit_metrics.items()},
            **{f"policy/{k}": v for k, v in pol_metrics.items()},
        }
        state = s.replace(
            model=model_state, planner=ps, buffer=buf, policy_buffer=pbuf, key=key, env_steps=steps
        )
        return state, metrics

    @partial(jax.jit, static_argnums=0)
    def train_epoch(self, state: AgentSeedState) -> tuple[AgentSeedState, dict[str, jax.Array]]:
        """One iteration of Algorithm 1 for every seed: fit, `episodes_per_epoch` MPC episodes,
        [distil]. Metrics have a leading [S] axis."""
        return jax.vmap(self._epoch_seed, axis_name=SEED_AXIS)(state)
