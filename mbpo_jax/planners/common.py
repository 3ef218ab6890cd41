"""What every planner shares: the planning model, particle rollouts, scoring, CEM refits.

A planner never sees an environment or an ensemble directly. It sees a `PlanningModel`: three
pure functions (dynamics, reward, termination) plus a pytree of model parameters passed at call
time, so the same planner runs on the true dynamics of a toy system (tests) or on a learned
ensemble state that changes every epoch (no retrace: the state is a traced argument).

Shapes: O = observation size, A = action size, H = horizon, N = candidates (population),
P = particles per candidate (PETS trajectory sampling), D = flattened policy parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct

PRNGKey = jax.Array

# (params, obs [R, O], action [R, A], key, particle [R] int32) -> next_obs [R, O]
DynamicsFn = Callable[[Any, jax.Array, jax.Array, PRNGKey, jax.Array], jax.Array]
# (obs [..., O], action [..., A], next_obs [..., O]) -> [...]
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
TerminationFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
# (obs [N, P, O], step input for one time step) -> action [N, P, A]
ActionFn = Callable[[jax.Array, Any], jax.Array]

ACTION_LOW = -1.0
ACTION_HIGH = 1.0


@dataclasses.dataclass(frozen=True)
class PlanningModel:
    """The world as a planner sees it; hashable, so it is static under `jit`.

    Attributes:
        dynamics_fn: `(params, obs [R, O], action [R, A], key, particle [R]) -> next_obs [R, O]`.
            `particle` is the particle index in [0, P) of each row, so an ensemble adapter can
            keep one member per particle (PETS TS-inf); true dynamics ignore it.
        reward_fn: `(obs, action, next_obs) -> reward`, batched over leading axes (the
            environments' `reward_fn`).
        termination_fn: `(obs, action, next_obs) -> bool`, batched; None for never-terminating
            tasks. Rewards after a predicted termination are not counted.
    """

    dynamics_fn: DynamicsFn
    reward_fn: RewardFn
    termination_fn: TerminationFn | None = None


def true_model(env: Any) -> PlanningModel:
    """A `PlanningModel` on an environment's exact dynamics (for tests and upper bounds).

    Works for environments whose `step` is a function of the observation alone (the toy
    point-mass); the model parameters are ignored (pass `None`).
    """
    from brax.envs.base import State

    def dynamics_fn(params, obs, action, key, particle):
        del params, key, particle

        def one(o, a):
            s = State(pipeline_state=None, obs=o, reward=jnp.float32(0), done=jnp.float32(0))
            return env.step(s, a).obs

        return jax.vmap(one)(obs, action)

    return PlanningModel(dynamics_fn, env.reward_fn, env.termination_fn)


@struct.dataclass
class PlannerState:
    """State carried by a planner across control steps (and episodes).

    Attributes:
        mean: [H, A] warm start: the previous solution shifted by one step (CEM, MPPI), or the
            mean of the planner's search distribution; zeros after `reset`.
        policy: policy network parameters (POPLIN, MB-MF); None for pure planners.
        opt_state: optax state of the policy distillation; None for pure planners.
    """

    mean: jax.Array
    policy: Any = None
    opt_state: Any = None


def shift(mean: jax.Array, fill: float = 0.0) -> jax.Array:
    """Warm start of the next control step: drops the executed step, appends `fill`.

    Args:
        mean: [H, A] solution of this step.
        fill: value of the new last step (PETS and PDDM append the initial mean, 0).

    Returns:
        [H, A] the shifted sequence.
    """
    return jnp.concatenate([mean[1:], jnp.full_like(mean[:1], fill)], axis=0)


def rollout(
    model: PlanningModel,
    params: Any,
    obs: jax.Array,
    action_fn: ActionFn,
    xs: Any,
    key: PRNGKey,
    num_candidates: int,
    num_particles: int,
    discount: float = 1.0,
) -> tuple[jax.Array, jax.Array]:
    """Propagates N candidates x P particles from `obs` and returns each candidate's score.

    PETS (Chua et al. 2018, sec. 5) scores a candidate by the mean over its particles of the
    summed predicted reward; rewards after a predicted termination are masked out. One
    `lax.scan` over the horizon; all N*P rows go through the dynamics in one call per step.

    Args:
        model: the planning model.
        params: model parameters (ensemble state, or None for true dynamics).
        obs: [O] current observation.
        action_fn: `(obs [N, P, O], x_t) -> action [N, P, A]`: open loop (ignores obs) or closed
            loop (a policy, POPLIN).
        xs: per-step inputs with leading axis H (e.g. actions [H, N, A]).
        key: PRNG key for the dynamics' sampling.
        num_candidates: N.
        num_particles: P.
        discount: per-step discount of the predicted reward (1 in PETS/PDDM).

    Returns:
        returns: [N] mean over particles of the (discounted) predicted return.
        actions: [H, N, A] the actions particle 0 of each candidate took (equal to the open-loop
            sequence; for closed-loop candidates the first step is the same for all particles).
    """
    n, p = num_candidates, num_particles
    horizon = jax.tree.leaves(xs)[0].shape[0]
    particle = jnp.tile(jnp.arange(p, dtype=jnp.int32), n)  # [N*P], row n*P + j is particle j
    state0 = jnp.broadcast_to(obs, (n, p, obs.shape[-1]))
    keys = jax.random.split(key, horizon)

    def step(carry, inp):
        s, alive, ret, disc = carry
        x_t, k = inp
        a = jnp.clip(action_fn(s, x_t), ACTION_LOW, ACTION_HIGH)  # [N, P, A]
        s_flat = s.reshape(n * p, -1)
        a_flat = a.reshape(n * p, -1)
        s2 = model.dynamics_fn(params, s_flat, a_flat, k, particle)
        r = model.reward_fn(s_flat, a_flat, s2).reshape(n, p)
        ret = ret + disc * alive * r
        if model.termination_fn is not None:
            done = model.termination_fn(s_flat, a_flat, s2).reshape(n, p)
            alive = alive * (1.0 - done.astype(alive.dtype))
        # Guard against a model that diverges: a NaN return would poison top-k and softmax.
        s2 = jnp.nan_to_num(s2.reshape(n, p, -1), posinf=1e6, neginf=-1e6)
        return (s2, alive, ret, disc * discount), a[:, 0]

    init = (state0, jnp.ones((n, p)), jnp.zeros((n, p)), jnp.float32(1.0))
    (_, _, ret, _), actions = jax.lax.scan(step, init, (xs, keys))
    ret = jnp.nan_to_num(ret, nan=-jnp.inf).mean(axis=1)
    return ret, actions


def score_sequences(
    model: PlanningModel,
    params: Any,
    obs: jax.Array,
    actions: jax.Array,
    key: PRNGKey,
    num_particles: int,
    discount: float = 1.0,
) -> jax.Array:
    """Open-loop scores of action sequences (random shooting, CEM, MPPI).

    Args:
        model: the planning model.
        params: model parameters.
        obs: [O] current observation.
        actions: [N, H, A] candidate sequences (clipped to [-1, 1] before use).
        key: PRNG key.
        num_particles: P particles per sequence.
        discount: per-step discount.

    Returns:
        [N] mean predicted return of each sequence.
    """
    n = actions.shape[0]
    xs = jnp.swapaxes(actions, 0, 1)  # [H, N, A]
    action_fn = lambda s, a_t: jnp.broadcast_to(a_t[:, None], (*s.shape[:2], a_t.shape[-1]))
    ret, _ = rollout(model, params, obs, action_fn, xs, key, n, num_particles, discount)
    return ret


class CEMStats(struct.PyTreeNode):
    """Per-iteration diagnostics of a CEM search (stacked over iterations by `lax.scan`).

    Attributes:
        std: [I] mean standard deviation of the sampling distribution before each refit.
        elite_return: [I] mean return of the elites of each iteration.
        best_return: [I] best return of each iteration.
    """

    std: jax.Array
    elite_return: jax.Array
    best_return: jax.Array


def cem_refit(
    mean: jax.Array,
    var: jax.Array,
    samples: jax.Array,
    returns: jax.Array,
    num_elites: int,
    alpha: float,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One CEM refit with momentum (PETS, Chua et al. 2018, appendix; POPLIN eq. 5-6).

    mean' = alpha * mean + (1 - alpha) * mean(elites), var' likewise with the elites' variance.

    Args:
        mean: [...] current mean.
        var: [...] current variance.
        samples: [N, ...] samples of this iteration.
        returns: [N] their scores.
        num_elites: number of best samples refitted to.
        alpha: momentum, the weight kept on the old distribution.

    Returns:
        (new mean, new variance, elite returns [num_elites]).
    """
    elite_ret, idx = jax.lax.top_k(returns, num_elites)
    elites = samples[idx]
    new_mean = alpha * mean + (1.0 - alpha) * elites.mean(axis=0)
    new_var = alpha * var + (1.0 - alpha) * elites.var(axis=0)
    return new_mean, new_var, elite_ret


def truncated_gaussian(
    key: PRNGKey, mean: jax.Array, var: jax.Array, shape: tuple[int, ...], bounded: bool
) -> jax.Array:
    """Samples `mean + std * eps`, eps ~ N(0, 1) truncated to [-2, 2] (as PETS' CEM does).

    When `bounded`, the variance is first capped so that two standard deviations stay inside
    [-1, 1] (PETS: `constrained_var = min(var, (mean - lb)^2 / 4, (ub - mean)^2 / 4)`), so no
    sample leaves the action box.

    Args:
        key: PRNG key.
        mean: [...] mean.
        var: [...] variance.
        shape: leading sample shape, e.g. (N,).
        bounded: cap the variance to the action bounds (action-space search only).

    Returns:
        [*shape, ...] samples.
    """
    if bounded:
        lb_dist, ub_dist = mean - ACTION_LOW, ACTION_HIGH - mean
        var = jnp.minimum(var, jnp.minimum(jnp.square(lb_dist / 2), jnp.square(ub_dist / 2)))
    eps = jax.random.truncated_normal(key, -2.0, 2.0, (*shape, *mean.shape))
    return mean + jnp.sqrt(var) * eps


class PlanInfo(struct.PyTreeNode):
    """What one `plan` call reports (all planners fill every field; unused ones are zeros).

    Attributes:
        predicted_return: scalar, predicted return of the executed plan (its mean sequence, or
            the best sample for random shooting).
        stats: CEMStats over iterations ([1] for single-iteration planners).
    """

    predicted_return: jax.Array
    stats: CEMStats


@dataclasses.dataclass(frozen=True)
class Planner:
    """Base of the planners: `init`, `reset`, `plan`, and a no-op `fit_policy`.

    Subclasses are frozen dataclasses `(config, model, action_size)`; they are hashable and
    static under `jit`, and everything that changes lives in `PlannerState`.

    Attributes:
        config: the planner's frozen config (validated on construction).
        model: the planning model.
        action_size: A.
    """

    config: Any
    model: PlanningModel
    action_size: int

    #: True for planners with a policy network distilled from the planner's actions.
    distills: ClassVar[bool] = False

    def __post_init__(self):
        self.config.validate()
        if self.action_size <= 0:
            raise ValueError(f"action_size must be positive, got {self.action_size}")

    def init(self, key: PRNGKey, obs_size: int | None = None) -> PlannerState:
        """Initial planner state (zero warm start)."""
        del key, obs_size
        return PlannerState(mean=jnp.zeros((self.config.horizon, self.action_size)))

    def reset(self, state: PlannerState) -> PlannerState:
        """Start of an episode: forget the warm start, keep any policy."""
        return state.replace(mean=jnp.zeros_like(state.mean))

    def plan(
        self, state: PlannerState, params: Any, obs: jax.Array, key: PRNGKey
    ) -> tuple[jax.Array, PlannerState, PlanInfo]:
        """One MPC step: the action [A] to execute now, the next state, diagnostics."""
        raise NotImplementedError

    def fit_policy(
        self,
        state: PlannerState,
        obs: jax.Array,
        actions: jax.Array,
        key: PRNGKey,
        count: jax.Array | None = None,
    ) -> tuple[PlannerState, dict[str, jax.Array]]:
        """Distils the planner's actions into its policy; a no-op for pure planners.

        Args:
            state: planner state.
            obs: [B, O] observations where the planner acted.
            actions: [B, A] the planner's actions there.
            key: PRNG key.
            count: traced number of valid leading rows (a replay buffer's `size`); all if None.
        """
        del obs, actions, key, count
        return state, {}


def single_stats(best: jax.Array) -> CEMStats:
    """CEMStats of a one-shot planner."""
    z = jnp.zeros((1,))
    return CEMStats(std=z, elite_return=best[None], best_return=best[None])
