import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import replay
from mbpo_jax.types import Transition


def _batch(n, start=0, obs=3, act=2):
    v = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(
        obs=jnp.tile(v[:, None], (1, obs)),
        action=jnp.tile(v[:, None], (1, act)),
        reward=v,
        next_obs=jnp.tile(v[:, None], (1, obs)) + 1,
        terminal=jnp.zeros(n),
    )


def _example():
    return jax.tree.map(lambda x: x[0], _batch(1))


def test_insert_ring_and_size():
    buf = replay.init(_example(), capacity=5)
    buf = replay.insert(buf, _batch(3))
    assert int(buf.size) == 3 and int(buf.pos) == 3
    buf = replay.insert(buf, _batch(4, start=3))
    assert int(buf.size) == 5 and int(buf.pos) == 2
    # rows 5, 6 overwrote rows 0, 1
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [5, 6, 2, 3, 4])


def test_masked_insert_compacts():
    buf = replay.init(_example(), capacity=10)
    mask = jnp.array([True, False, True, False, True])
    buf = replay.insert(buf, _batch(5), mask)
    assert int(buf.size) == 3
    np.testing.assert_array_equal(np.asarray(buf.data.reward[:3]), [0, 2, 4])
    np.testing.assert_array_equal(np.asarray(buf.data.reward[3:]), 0)
    buf = replay.insert(buf, _batch(5, start=10), jnp.zeros(5, bool))
    assert int(buf.size) == 3 and int(buf.pos) == 3


def test_masked_insert_wraps():
    buf = replay.init(_example(), capacity=4)
    buf = replay.insert(buf, _batch(3))
    buf = replay.insert(buf, _batch(3, start=3), jnp.array([True, True, True]))
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [4, 5, 2, 3])
    assert int(buf.size) == 4 and int(buf.pos) == 2


def test_sample_only_valid_rows_and_no_retrace():
    buf = replay.init(_example(), capacity=100)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(buf, batch, key):
        buf = replay.insert(buf, batch)
        return buf, replay.sample(buf, key, 64)

    key = jax.random.PRNGKey(0)
    for i in range(4):
        key, sub = jax.random.split(key)
        buf, s = step(buf, _batch(7, start=7 * i), sub)
        assert float(s.reward.max()) < 7 * (i + 1)
    assert int(buf.size) == 28


def test_bad_capacity_and_oversized_batch():
    with pytest.raises(ValueError, match="capacity"):
        replay.init(_example(), capacity=0)
    buf = replay.init(_example(), capacity=2)
    with pytest.raises(ValueError, match="cannot insert 3"):
        replay.insert(buf, _batch(3))


def test_grow_keeps_rows_in_order():
    buf = replay.init(_example(), capacity=4)
    buf = replay.insert(replay.insert(buf, _batch(3)), _batch(3, start=3))  # 4, 5, 2, 3; pos 2
    big = replay.grow(buf, 7)
    assert big.capacity == 7 and int(big.size) == 4 and int(big.pos) == 4
    np.testing.assert_array_equal(np.asarray(big.data.reward), [2, 3, 4, 5, 0, 0, 0])
    big = replay.insert(big, _batch(2, start=6))
    np.testing.assert_array_equal(np.asarray(big.data.reward[:6]), [2, 3, 4, 5, 6, 7])
    part = replay.grow(replay.insert(replay.init(_example(), 4), _batch(2)), 5)
    np.testing.assert_array_equal(np.asarray(part.data.reward), [0, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="cannot shrink"):
        replay.grow(buf, 3)
