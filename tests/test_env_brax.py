"""Brax accepts the MJX environments unchanged: its training wrappers and its SAC agent.

Cost note: every MJX step compile costs 15-80 s on the 2-core CI CPU and `sac.train` compiles
the env step three times (prefill, training epoch, evaluator): on HalfCheetah it took 164 s of
a cold CI run, the slowest test of the suite. So the MJX environments go through Brax's
training wrappers by *tracing* (`jax.eval_shape` runs the wrapper code on abstract values
without an XLA compile), their compiled steps are checked in their own test files, and
`sac.train` runs end to end on the pure-JAX point mass, which is the same `brax.envs.Env`
interface and the same version-skew patch at a few seconds of compile.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from brax.training.agents.sac import train as sac

import envs
from mbpo_jax import brax_compat

MJX_ENVS = ["hopper", "halfcheetah", "halfcheetah_flip"]


@pytest.mark.parametrize("name", MJX_ENVS)
def test_brax_training_wrap_traces(name):
    env = envs.make(name)
    wrapped = brax_training.wrap(env, episode_length=10, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    state = jax.eval_shape(wrapped.reset, keys)
    assert state.obs.shape == (4, env.observation_size)
    actions = jax.ShapeDtypeStruct((4, env.action_size), np.float32)
    nxt = jax.eval_shape(wrapped.step, state, actions)
    assert nxt.obs.shape == (4, env.observation_size)
    assert nxt.reward.shape == (4,) and nxt.done.shape == (4,)
    assert "first_obs" in nxt.info and "truncation" in nxt.info


def test_brax_registry_builds_our_envs():
    from brax import envs as brax_envs

    for name in MJX_ENVS:
        env = brax_envs.get_environment(name)
        assert isinstance(env, envs.MjxEnv)


def test_brax_sac_trains_end_to_end(monkeypatch):
    # brax/jax version skew, not an env issue: patched for this test only
    monkeypatch.setattr(
        jax, "device_put_replicated", brax_compat.device_put_replicated, raising=False
    )
    env = envs.make("point_mass", dim=2)
    metrics_seen = []
    train = functools.partial(
        sac.train,
        num_timesteps=64,
        episode_length=8,
        num_envs=2,
        num_eval_envs=2,
        batch_size=8,
        min_replay_size=16,
        max_replay_size=256,
        num_evals=2,
        grad_updates_per_step=1,
        progress_fn=lambda step, m: metrics_seen.append((step, dict(m))),
    )
    make_policy, params, _ = train(environment=env)
    assert metrics_seen, "progress_fn was never called"
    reward = float(metrics_seen[-1][1]["eval/episode_reward"])
    assert np.isfinite(reward)
    obs = jax.numpy.zeros((env.observation_size,))
    action, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(0))
    assert action.shape == (env.action_size,)
    assert np.all(np.abs(np.asarray(action)) <= 1.0)
