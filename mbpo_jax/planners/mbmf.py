"""Nagabandi et al. 2018's MB-MF: an MPC expert's behaviour cloned into a model-free policy,
then model-free fine-tuning (survey 003, "model-based init of model-free"; the paper used
DAgger + TRPO/PPO, here the policy is SAC's, as the issue asks).

    agent = MBRLAgent(AgentConfig(planner="random_shooting", ...))   # 1. MPC data
    sac_state = behaviour_clone(sac, sac_state, obs, actions, key, count=...)   # 2. BC
    sac_state, buf, m = finetune(sac, env, sac_state, buf, key, steps)      # 3. SAC fine-tune
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import optax
from brax.envs.base import Env

from mbpo_jax import replay
from mbpo_jax.sac import SAC, SACState
from mbpo_jax.types import PRNGKey, Transition


@partial(jax.jit, static_argnames=("sac", "steps", "batch_size", "learning_rate"))
def behaviour_clone(
    sac: SAC,
    sac_state: SACState,
    obs: jax.Array,
    actions: jax.Array,
    key: PRNGKey,
    count: jax.Array | None = None,
    steps: int = 1000,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
) -> tuple[SACState, jax.Array]:
    """Fits SAC's policy mean to the MPC actions: min ||tanh(mu(s)) - a_MPC||^2 (Adam).

    The pre-tanh log-std is left to SAC's entropy tuning in the fine-tune phase.

    Args:
        sac: the SAC component (static).
        sac_state: its state; only `policy_params` changes.
        obs: [B, O] states the MPC controller visited.
        actions: [B, A] its actions.
        key: PRNG key.
        count: traced number of valid rows (a buffer's size); all B if None.
        steps: gradient steps.
        batch_size: minibatch rows.
        learning_rate: Adam step size.

    Returns:
        (SAC state with the cloned policy, BC loss per step [steps]).
    """
    total = obs.shape[0] if count is None else jnp.maximum(count, 1)
    opt = optax.adam(learning_rate)

    def loss_fn(p, o, a):
        mean, _ = sac.policy.apply({"params": p}, o)
        return jnp.mean(jnp.sum(jnp.square(jnp.tanh(mean) - a), -1))

    def step(carry, k):
        p, s = carry
        idx = jax.random.randint(k, (batch_size,), 0, total)
        loss, g = jax.value_and_grad(loss_fn)(p, obs[idx], actions[idx])
        u, s = opt.update(g, s, p)
        return (optax.apply_updates(p, u), s), loss

    p0 = sac_state.policy_params
    (p, _), losses = jax.lax.scan(step, (p0, opt.init(p0)), jax.random.split(key, steps))
    return sac_state.replace(policy_params=p), losses


@partial(jax.jit, static_argnames=("sac", "env", "steps", "episode_length"))
def finetune(
    sac: SAC,
    env: Env,
    sac_state: SACState,
    buffer: replay.ReplayBuffer,
    key: PRNGKey,
    steps: int,
    episode_length: int = 1000,
) -> tuple[SACState, replay.ReplayBuffer, dict[str, jax.Array]]:
    """Model-free SAC fine-tuning: one env step, one SAC update per step, one `lax.scan`.

    The buffer starts with the MPC data (so the critic sees the expert's transitions first).
    Episodes reset on termination or after `episode_length` steps (truncation is not terminal).

    Args:
        sac: SAC component (static).
        env: an unbatched environment (static).
        sac_state: SAC state (after `behaviour_clone`).
        buffer: replay buffer of real transitions.
        key: PRNG key.
        steps: environment steps (static).
        episode_length: time limit.

    Returns:
        (SAC state, buffer, metrics: mean return of the episodes finished, their count).
    """
    k_reset, k_loop = jax.random.split(key)
    batch = sac.config.batch_size

    def body(carry, k):
        s, es, t, ret, buf = carry
        k_act, k_batch, k_upd, k_reset = jax.random.split(k, 4)
        a = sac.act(s.policy_params, es.obs, k_act)
        nxt = env.step(es, a)
        term = nxt.done.astype(jnp.float32)
        tr = Transition(es.obs, a, nxt.reward, nxt.obs, term)
        buf = replay.insert(buf, jax.tree.map(lambda x: x[None], tr))
        s, _ = sac.update(s, replay.sample(buf, k_batch, batch), k_upd)
        ret = ret + nxt.reward
        end = (term > 0) | (t + 1 >= episode_length)
        fresh = env.reset(k_reset)
        es = jax.tree.map(lambda f, o: jnp.where(end, f, o), fresh, nxt)
        out = (jnp.where(end, ret, 0.0), end.astype(jnp.float32))
        return (s, es, jnp.where(end, 0, t + 1), jnp.where(end, 0.0, ret), buf), out

    init = (sac_state, env.reset(k_reset), jnp.int32(0), jnp.float32(0), buffer)
    (s, _, _, _, buffer), (rets, ends) = jax.lax.scan(body, init, jax.random.split(k_loop, steps))
    n = ends.sum()
    metrics = {
        "finetune/return": jnp.where(n > 0, rets.sum() / jnp.maximum(n, 1), jnp.nan),
        "finetune/episodes": n,
    }
    return s, buffer, metrics
