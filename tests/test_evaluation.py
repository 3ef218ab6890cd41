"""Test episodes against a plain Python loop over a tiny environment that ends at a known step."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from mbpo_jax.evaluation import record_episode, run_episodes


class Countdown(Env):
    """obs [t, T]: ends at step T (1-12, drawn from the reset key); reward action + t, and NaN
    once stepped past its end, as a diverged MJX state would give."""

    def reset(self, rng: jax.Array) -> State:
        stop = jax.random.randint(rng, (), 1, 13).astype(jnp.float32)
        return State(None, jnp.array([0.0, stop]), jnp.float32(0), jnp.float32(0))

    def step(self, state: State, action: jax.Array) -> State:
        t, stop = state.obs[0] + 1, state.obs[1]
        reward = jnp.where(t > stop, jnp.nan, action[0] + t)
        return State(None, jnp.array([t, stop]), reward, (t >= stop).astype(jnp.float32))

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "test"


def _expected(reset_keys, offsets, act_key, limit):
    """Each episode stepped alone in Python: the same start, policy and key per step."""
    returns = np.zeros(reset_keys.shape[:2])
    lengths = np.zeros(reset_keys.shape[:2], int)
    for s in range(reset_keys.shape[0]):
        for i in range(reset_keys.shape[1]):
            stop = int(jax.random.randint(reset_keys[s, i], (), 1, 13))
            for t in range(min(stop, limit)):
                noise = float(jax.random.uniform(jax.random.fold_in(act_key, t)))
                returns[s, i] += offsets[s] + 0.1 * t + noise + (t + 1)
                lengths[s, i] += 1
    return returns, lengths


def _policy(offsets):
    def policy(obs, k):  # obs [S, N, 2]: a per-seed offset, as per-seed parameters give
        assert obs.shape[:2] == (offsets.shape[0], 4)
        return offsets[:, None, None] + 0.1 * obs[..., :1] + jax.random.uniform(k)

    return policy


def test_returns_and_lengths_match_a_python_loop_and_ignore_steps_past_the_end():
    reset_keys = jax.random.split(jax.random.PRNGKey(0), 12).reshape(3, 4, 2)
    offsets = jnp.array([0.0, 1.0, -2.0])
    act_key = jax.random.PRNGKey(5)
    for limit in (1000, 6):  # every episode ends by itself; the time limit cuts some
        ep = jax.jit(run_episodes, static_argnums=(0, 1, 4))(
            Countdown(), _policy(offsets), reset_keys, act_key, limit
        )
        assert ep.returns.shape == ep.lengths.shape == (3, 4)
        assert ep.returns.dtype == jnp.float32 and ep.lengths.dtype == jnp.int32
        returns, lengths = _expected(reset_keys, offsets, act_key, limit)
        np.testing.assert_array_equal(ep.lengths, lengths)
        np.testing.assert_allclose(ep.returns, returns, rtol=1e-6)
    assert len(set(lengths.ravel())) > 2  # the episodes end at different steps


def test_typed_keys_and_a_flat_batch_give_the_same_episodes():
    raw = jax.random.split(jax.random.PRNGKey(1), 4)

    def policy(obs, k):
        return 0.1 * obs[..., :1]

    a = run_episodes(Countdown(), policy, raw, jax.random.PRNGKey(0), 20)
    b = run_episodes(Countdown(), policy, jax.random.wrap_key_data(raw), jax.random.PRNGKey(0), 20)
    assert a.returns.shape == (4,)
    np.testing.assert_array_equal(a.returns, b.returns)
    np.testing.assert_array_equal(a.lengths, b.lengths)


class _Pos(NamedTuple):
    qpos: jax.Array


class PositionedCountdown(Countdown):
    """Countdown with MuJoCo-like data: qpos [1] is the step count."""

    def reset(self, rng: jax.Array) -> State:
        s = super().reset(rng)
        return s.replace(pipeline_state=_Pos(s.obs[:1]))

    def step(self, state: State, action: jax.Array) -> State:
        s = super().step(state, action)
        return s.replace(pipeline_state=_Pos(s.obs[:1]))


def test_record_episode_is_run_episodes_episode_with_its_positions():
    reset_keys = jax.random.split(jax.random.PRNGKey(3), 6)
    act_key = jax.random.PRNGKey(4)
    offsets = jnp.zeros(1)
    limit = 9
    want = run_episodes(Countdown(), _policy_flat(offsets), reset_keys, act_key, limit)
    record = jax.jit(record_episode, static_argnums=(0, 1, 4))
    for i in range(6):
        for env in (Countdown(), PositionedCountdown()):
            got = record(env, _policy_flat(offsets), reset_keys[i], act_key, limit)
            assert got.rewards.shape == (limit,) and int(got.length) == int(want.lengths[i])
            np.testing.assert_allclose(float(got.rewards.sum()), float(want.returns[i]), 1e-6)
            n = int(got.length)
            assert np.all(np.asarray(got.rewards)[n:] == 0)  # no NaN from past the end
            if env.__class__ is Countdown:
                assert got.qpos is None
                continue
            # the initial state, then each step's, then the final one repeated
            qpos = np.asarray(got.qpos)[:, 0]
            assert qpos.shape == (limit + 1,)
            np.testing.assert_array_equal(qpos[: n + 1], np.arange(n + 1))
            np.testing.assert_array_equal(qpos[n:], n)


def _policy_flat(offsets):
    def policy(obs, k):  # obs [..., 2], any batch shape
        return offsets[0] + 0.1 * obs[..., :1] + jax.random.uniform(k)

    return policy
