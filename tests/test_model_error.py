"""mbpo_jax/model_error.py: real segments cut from D_env, and open-loop errors of known models."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import model_error, replay
from mbpo_jax.model_error import chronological, open_loop_errors, segments
from mbpo_jax.types import Transition


def _rows(n, obs_dim=2):
    """n rows of one environment's trajectory x' = x + a, reward = a[0]."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (n, obs_dim)).astype(np.float32)
    obs = np.concatenate([np.zeros((1, obs_dim), np.float32), np.cumsum(actions, 0)])
    return Transition(obs[:-1], actions, actions[:, 0].copy(), obs[1:], np.zeros(n, np.float32))


def test_chronological_unrolls_a_full_ring_buffer_oldest_first():
    rows = _rows(7)
    buf = replay.init(jax.tree.map(lambda x: x[0], rows), 5)
    for i in range(7):
        buf = replay.insert(buf, jax.tree.map(lambda x, i=i: jnp.asarray(x[i : i + 1]), rows))
    got = chronological(buf)
    np.testing.assert_array_equal(got.obs, rows.obs[2:])
    part = replay.insert(
        replay.init(jax.tree.map(lambda x: x[0], rows), 5),
        jax.tree.map(lambda x: jnp.asarray(x[:3]), rows),
    )
    np.testing.assert_array_equal(chronological(part).reward, rows.reward[:3])


def test_segments_follow_each_environment_and_stop_at_resets_and_terminals():
    # two environments interleaved (rows e, e + 2, ...); env 1 auto-resets after its step 3
    # (its next row starts elsewhere) and env 0 terminates at its step 5
    a, b = _rows(8), _rows(8)
    b = b._replace(obs=b.obs + 10, next_obs=b.next_obs + 10)
    b.obs[4:] += 100  # a fresh start: next_obs[3] is no longer obs[4]
    b.next_obs[4:] += 100
    a.terminal[5] = 1.0
    rows = jax.tree.map(lambda x, y: np.stack([x, y], 1).reshape(16, *x.shape[1:]), a, b)
    horizon = 3
    segs, starts = segments(rows, num_envs=2, horizon=horizon)

    want = []
    for s in range(16 - 2 * (horizon - 1)):
        idx = [s + 2 * h for h in range(horizon)]
        ok = all(
            np.array_equal(rows.next_obs[i], rows.obs[j]) and rows.terminal[i] == 0
            for i, j in itertools.pairwise(idx)
        )
        want += [s] if ok else []
    np.testing.assert_array_equal(starts, want)
    # env 0's segments may end on its terminal step 5 but not run past it; env 1 none across 3-4
    assert 2 * 3 + 0 in want and 2 * 4 + 0 not in want  # start at env 0's step 3 or 4
    assert 2 * 2 + 1 not in want and 2 * 4 + 1 in want
    i = list(starts).index(2 * 4 + 1)
    np.testing.assert_array_equal(segs.obs[i], np.concatenate([b.obs[4:5], b.next_obs[4:7]]))
    np.testing.assert_array_equal(segs.actions[i], b.action[4:7])
    # only the newest rows: every step of a segment inside them
    _, newest = segments(rows, num_envs=2, horizon=horizon, last=8)
    np.testing.assert_array_equal(newest, [s for s in want if s >= 8])


def test_open_loop_errors_are_zero_for_the_true_model_and_grow_as_a_known_bias_compounds():
    segs, _ = segments(_rows(40), num_envs=1, horizon=5)
    var = np.array([0.5, 2.0])

    def true_step(state, obs, action, key):
        return obs + action, action[:, 0]

    exact = open_loop_errors(true_step, None, segs, var, jax.random.PRNGKey(0))
    np.testing.assert_allclose(exact.model, 0.0, atol=1e-10)
    np.testing.assert_allclose(exact.reward_abs, 0.0, atol=1e-7)
    bias = np.array([0.1, -0.2], np.float32)

    def biased(state, obs, action, key):
        return obs + action + state, action[:, 0] + 0.3

    got = open_loop_errors(biased, jnp.asarray(bias), segs, var, jax.random.PRNGKey(0))
    h = np.arange(1, 6)
    np.testing.assert_allclose(got.model, np.mean((h[:, None] * bias) ** 2 / var, 1), rtol=1e-5)
    np.testing.assert_allclose(got.reward_abs, 0.3, rtol=1e-5)
    # holding the start: the real displacement after h steps, by hand
    drift = segs.obs[:, 1:] - segs.obs[:, :1]
    np.testing.assert_allclose(got.no_change, np.mean(drift**2 / var, -1).mean(0), rtol=1e-5)
    # another state of the same shape runs the same compiled rollout
    compiled = model_error._rollout._cache_size()
    again = open_loop_errors(biased, jnp.asarray(2 * bias), segs, var, jax.random.PRNGKey(0))
    np.testing.assert_allclose(again.model, 4 * got.model, rtol=1e-5)
    assert model_error._rollout._cache_size() == compiled
    # a dimension without variance is left out rather than dividing by zero
    half = open_loop_errors(
        biased, jnp.asarray(bias), segs, np.array([0.5, 0.0]), jax.random.PRNGKey(0)
    )
    np.testing.assert_allclose(half.model, (h * 0.1) ** 2 / 0.5, rtol=1e-5)
    with pytest.raises(ValueError, match="no segments"):
        open_loop_errors(true_step, None, segments(_rows(3), 1, 5)[0], var, jax.random.PRNGKey(0))
