"""Test episodes of a policy: the figure every learning curve of the papers plots.

MBPO (Janner et al. 2019, Fig. 2) and SAC (Haarnoja et al. 2018b) report the undiscounted return
of the deterministic policy over whole episodes, cut at the time limit. Here the episodes of a
batch run side by side in one `lax.while_loop` that stops once every episode has ended (so a
policy that falls early is cheap to test, and one that stays up costs up to `episode_length`
steps), and each episode's return and length are kept: the length says whether a Hopper policy
stays up, which the return alone does not separate from a fast one that falls.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env

from mbpo_jax.types import PRNGKey


class Episodes(NamedTuple):
    """Outcomes of a batch of test episodes, batch shape B of the reset keys.

    Attributes:
        returns: [*B] float32 undiscounted returns (rewards up to and including the ending step).
        lengths: [*B] int32 steps taken, at most the time limit.
    """

    returns: jax.Array
    lengths: jax.Array


def _batch_shape(keys: jax.Array) -> tuple[int, ...]:
    # typed keys ([*B]) or raw uint32 ones ([*B, 2])
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return keys.shape
    return keys.shape[:-1]


def run_episodes(
    env: Env,
    policy: Callable[[jax.Array, PRNGKey], jax.Array],
    reset_keys: jax.Array,
    act_key: PRNGKey,
    episode_length: int,
) -> Episodes:
    """Runs one episode per reset key until it terminates or reaches `episode_length` steps.

    Args:
        env: unbatched environment (`envs.make`), stepped vmapped over the whole batch.
        policy: (obs [*B, O], key) -> actions [*B, A]; B keeps its shape, so a policy with a
            leading seed axis in its parameters sees [S, N, O] for keys of shape [S, N].
        reset_keys: [*B] PRNG keys of the initial states (B of any rank).
        act_key: PRNG key of the policy, folded with the step index each step.
        episode_length: static time limit.

    Returns:
        Episodes with [*B] returns and lengths.
    """
    batch = _batch_shape(reset_keys)
    n = math.prod(batch)
    flat_keys = reset_keys.reshape((n, *reset_keys.shape[len(batch) :]))
    state = jax.vmap(env.reset)(flat_keys)

    def cond(carry):
        t, _, alive, _, _ = carry
        return (t < episode_length) & jnp.any(alive)

    def body(carry):
        t, s, alive, ret, length = carry
        obs = s.obs.reshape((*batch, *s.obs.shape[1:]))
        action = policy(obs, jax.random.fold_in(act_key, t))
        s = jax.vmap(env.step)(s, action.reshape((n, *action.shape[len(batch) :])))
        # `where`, not a product: a terminated MJX state may step into NaNs.
        ret = ret + jnp.where(alive, s.reward, 0.0)
        length = length + alive.astype(jnp.int32)
        return t + 1, s, alive & (s.done == 0), ret, length

    alive = jnp.ones((n,), bool)
    carry = (jnp.int32(0), state, alive, jnp.zeros((n,), jnp.float32), jnp.zeros((n,), jnp.int32))
    _, _, _, returns, lengths = jax.lax.while_loop(cond, body, carry)
    return Episodes(returns.reshape(batch), lengths.reshape(batch))


class Trajectory(NamedTuple):
    """One recorded episode, padded to the time limit T: steps at and after `length` repeat
    the final state, with zero reward.

    Attributes:
        qpos: [T + 1, nq] generalised positions, the initial state first (MJX environments;
            None for an environment without MuJoCo data, which has nothing to draw).
        rewards: [T] float32.
        length: int32 steps until the episode ended or the limit.
    """

    qpos: jax.Array | None
    rewards: jax.Array
    length: jax.Array


def record_episode(
    env: Env,
    policy: Callable[[jax.Array, PRNGKey], jax.Array],
    reset_key: PRNGKey,
    act_key: PRNGKey,
    episode_length: int,
) -> Trajectory:
    """One episode of `policy` from `env.reset(reset_key)`, with the positions for a replay.

    The same episode as `run_episodes` with that reset key and act key runs (its return is
    `rewards.sum()`), scanned to the static limit so the positions come out as one array.

    Args:
        env: unbatched environment.
        policy: (obs [O], key) -> action [A].
        reset_key: PRNG key of the initial state.
        act_key: PRNG key of the policy, folded with the step index each step.
        episode_length: static time limit T.
    """
    first = env.reset(reset_key)

    def qpos(s):
        return None if s.pipeline_state is None else s.pipeline_state.qpos

    def step(carry, t):
        s, alive = carry
        nxt = env.step(s, policy(s.obs, jax.random.fold_in(act_key, t)))
        # an ended episode keeps its final state (a terminated MJX state may step into NaNs)
        s = jax.tree.map(lambda new, old: jnp.where(alive, new, old), nxt, s)
        reward = jnp.where(alive, nxt.reward, 0.0)
        return (s, alive & (nxt.done == 0)), (qpos(s), reward, alive)

    (_, _), (positions, rewards, alive) = jax.lax.scan(
        step, (first, jnp.bool_(True)), jnp.arange(episode_length)
    )
    if positions is not None:
        positions = jnp.concatenate([qpos(first)[None], positions])
    return Trajectory(positions, rewards, alive.sum().astype(jnp.int32))
