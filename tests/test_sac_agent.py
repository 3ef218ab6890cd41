import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.toy import PointMass
from mbpo_jax.agents import SACAgent, SACAgentConfig
from mbpo_jax.evaluation import run_episodes
from mbpo_jax.sac import SACConfig

TINY = SACAgentConfig(
    num_envs=4,
    replay_capacity=256,
    steps_per_epoch=4,
    updates_per_step=2,
    warmup_steps=6,
    episode_length=5,
    eval_episodes=4,
    sac=SACConfig(hidden_sizes=(16,), batch_size=16),
)


class _TerminatingPointMass(PointMass):
    """PointMass that terminates once the point is within 0.3 of the origin (test only)."""

    def step(self, state, action):
        state = super().step(state, action)
        return state.replace(done=(jnp.max(jnp.abs(state.obs)) < 0.3).astype(jnp.float32))


def test_stored_transitions_use_final_obs_and_terminal_without_truncation():
    env = _TerminatingPointMass(dim=1)
    cfg = dataclasses.replace(TINY, warmup_steps=40, episode_length=3)
    state = SACAgent(cfg, env).init(jax.random.PRNGKey(0))
    d = jax.tree.map(np.asarray, state.buffer.data)
    n = int(state.buffer.size)
    assert n == 40 * 4
    # next_obs is where the step went, also at episode ends (never the auto-reset obs)
    expected = d.obs[:n] + env.step_size * np.clip(d.action[:n], -1, 1)
    np.testing.assert_allclose(d.next_obs[:n], expected, atol=1e-6)
    # terminal exactly where the task terminated; time-limit truncations are not terminal
    np.testing.assert_array_equal(d.terminal[:n], (np.abs(d.next_obs[:n, 0]) < 0.3))
    assert 0 < d.terminal[:n].sum() < n
    assert int(state.env_steps) == n


def test_seed_axis_gives_different_runs_and_matches_single_run():
    agent = SACAgent(TINY, envs.make("point_mass", dim=2))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    vstates = jax.vmap(agent.init)(keys)
    vstates, vm = jax.vmap(agent.train_epoch)(vstates)
    vstates, vm = jax.vmap(agent.train_epoch)(vstates)
    assert vm["critic_loss"].shape == (2,)
    assert not np.allclose(vm["critic_loss"][0], vm["critic_loss"][1])
    assert not np.allclose(
        vstates.sac.policy_params["mlp"]["out"]["kernel"][0],
        vstates.sac.policy_params["mlp"]["out"]["kernel"][1],
    )
    single = agent.init(keys[0])
    single, m = agent.train_epoch(single)
    single, m = agent.train_epoch(single)
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], vstates), single, atol=1e-4)
    np.testing.assert_allclose(vm["critic_loss"][0], m["critic_loss"], rtol=1e-4)
    assert int(single.epoch) == 2
    assert int(single.sac.step) == 2 * TINY.steps_per_epoch * TINY.updates_per_step
    assert int(m["env_steps"]) == (TINY.warmup_steps + 2 * TINY.steps_per_epoch) * TINY.num_envs


def test_learns_point_mass_to_near_optimal():
    """SAC on PointMass(dim=1), 20-step episodes, 3,200 gradient updates (4 epochs).

    Tolerance: the deterministic policy's mean return over the same 64 initial states must be
    within 10% of the exact optimal policy's (optimal ~ -1.75, uniform random ~ -12).
    """
    env = envs.make("point_mass", dim=1)
    cfg = SACAgentConfig(
        num_envs=8,
        replay_capacity=20_000,
        steps_per_epoch=100,
        updates_per_step=8,
        warmup_steps=25,
        episode_length=20,
        eval_episodes=64,
        sac=SACConfig(
            hidden_sizes=(64, 64),
            batch_size=128,
            discount=0.9,
            learning_rate=1e-3,
            init_alpha=0.1,
        ),
    )
    agent = SACAgent(cfg, env)
    state = agent.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(123)
    before = float(agent.evaluate(state, key)["return"])
    for _ in range(4):
        state, metrics = agent.train_epoch(state)
    learned = float(agent.evaluate(state, key)["return"])
    # the optimum from the same start states as the agent's evaluation
    k_reset, k_act = jax.random.split(key)
    optimal = run_episodes(
        env, lambda obs, k: env.optimal_action(obs), jax.random.split(k_reset, 64), k_act, 20
    )
    optimal = float(optimal.returns.mean())
    assert all(np.isfinite(float(v)) for k, v in metrics.items() if k != "train_return")
    assert learned >= optimal - 0.1 * abs(optimal), (before, learned, optimal)
    assert learned <= optimal + 1e-4  # sanity: nothing beats the optimum


@pytest.mark.parametrize(
    "field,value",
    [
        ("num_envs", 0),
        ("replay_capacity", 0),
        ("steps_per_epoch", 0),
        ("updates_per_step", -1),
        ("warmup_steps", -1),
        ("episode_length", 0),
        ("eval_episodes", 0),
    ],
)
def test_config_validate_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(TINY, **{field: value}).validate()
