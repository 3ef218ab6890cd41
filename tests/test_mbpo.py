"""MBPO end to end on the pure-JAX point mass (tiny sizes; see conftest.tiny_mbpo)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import checkpoint
from mbpo_jax.config import preset
from mbpo_jax.mbpo import MBPO
from tests.conftest import tiny_mbpo


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


@pytest.fixture(scope="module")
def two_seed_run():
    """Four epochs of a 2-seed run: epoch 1 explores, epochs 2-4 learn (k = 1, 2, 3)."""
    algo = MBPO(tiny_mbpo())
    state = algo.init(seeds=[0, 1])
    states, metrics = [_copy(state)], []
    for _ in range(4):
        state, m = algo.train_epoch(state)
        states.append(_copy(state))
        metrics.append(jax.device_get(m))
    return algo, states, metrics


def test_epochs_run_finite_and_compile_once(two_seed_run):
    algo, states, metrics = two_seed_run
    assert algo._train_epoch_jit._cache_size() == 1
    for m in metrics[1:]:
        for name, v in m.items():
            assert v.shape == (2,), name
            if name != "train/return" or m["train/episodes"].min() > 0:
                assert np.all(np.isfinite(v)), name
    # exploration epoch: no model fit, no SAC update
    assert metrics[0]["model/fits"][0] == 0 and np.isnan(metrics[0]["rollout/length"][0])


def test_buffer_sizes_and_schedule(two_seed_run):
    algo, states, metrics = two_seed_run
    cfg = algo.config
    np.testing.assert_array_equal(states[-1].seeds.env_buffer.size, [160, 160])
    assert int(states[-1].step) == 160 and int(states[-1].epoch) == 4
    # k follows the schedule (0, 2, 1, 3) over learning epochs 0, 1, 2
    assert [float(m["rollout/length"][0]) for m in metrics[1:]] == [1.0, 2.0, 3.0]
    assert [float(m["model/fits"][0]) for m in metrics] == [0, 2, 2, 2]
    # point mass never terminates: each fit inserts batch * k rows, ring capped at capacity
    inserted = cfg.rollout_batch_size * 2 * (1 + 2 + 3)
    assert cfg.model_capacity == 32 * 3 * 2
    np.testing.assert_array_equal(
        states[-1].seeds.model_buffer.size, [min(inserted, cfg.model_capacity)] * 2
    )
    sizes = [int(s.seeds.model_buffer.size[0]) for s in states]
    assert sizes[:3] == [0, 0, 64]


def test_real_model_mix_in_sac_batches(two_seed_run):
    algo, states, _ = two_seed_run
    cfg = algo.config
    assert cfg.sac_real_batch == 2  # 0.1 of 20
    s = jax.tree.map(lambda x: x[0], states[-1].seeds)
    # mark the buffers so that each batch row tells where it came from
    mark = lambda buf, v: buf.replace(
        data=buf.data._replace(reward=jnp.full(buf.capacity, v, jnp.float32))
    )
    s = s.replace(env_buffer=mark(s.env_buffer, 1.0), model_buffer=mark(s.model_buffer, -1.0))
    rewards = np.asarray(algo.sac_batches(s, jax.random.PRNGKey(0)).reward)
    assert rewards.shape == (cfg.num_sac_updates, cfg.sac.batch_size)
    np.testing.assert_array_equal((rewards > 0).sum(axis=1), cfg.sac_real_batch)
    np.testing.assert_array_equal((rewards < 0).sum(axis=1), 18)


def test_seeds_differ_and_seed0_equals_single_run(two_seed_run):
    algo, states, _ = two_seed_run
    p = states[-1].seeds.sac.policy_params
    leaf = jax.tree.leaves(p)[0]
    assert not np.allclose(leaf[0], leaf[1])
    single = MBPO(tiny_mbpo())
    state = single.init(seeds=[0])
    for _ in range(4):
        state, _ = single.train_epoch(state)
    for a, b in zip(
        jax.tree.leaves(state.seeds.sac.policy_params), jax.tree.leaves(p), strict=True
    ):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)


def test_resume_continues_exactly(two_seed_run, tmp_path):
    algo, states, metrics = two_seed_run
    checkpoint.save(str(tmp_path), 2, states[2])
    step, restored = checkpoint.restore(str(tmp_path), algo.init(seeds=[0, 1]))
    assert step == 2
    restored, _ = algo.train_epoch(restored)
    restored, m4 = algo.train_epoch(restored)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states[4]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name, v in m4.items():
        np.testing.assert_array_equal(v, metrics[3][name], err_msg=name)


def test_evaluate_shapes_and_determinism(two_seed_run):
    algo, states, _ = two_seed_run
    r1 = algo.evaluate(states[-1], jax.random.PRNGKey(3))
    r2 = algo.evaluate(states[-1], jax.random.PRNGKey(3))
    assert r1.shape == (2, algo.config.eval_episodes)
    np.testing.assert_array_equal(r1, r2)


def test_learns_point_mass_better_than_random():
    cfg = dataclasses.replace(preset("point_mass"), total_steps=800).validate()
    algo = MBPO(cfg)
    state = algo.init(seeds=[0])
    key = jax.random.PRNGKey(7)
    before = float(algo.evaluate(state, key).mean())
    for _ in range(cfg.total_steps // cfg.steps_per_epoch):
        state, _ = algo.train_epoch(state)
    after = float(algo.evaluate(state, key).mean())
    # random policy ~ -10 over 20 steps; the optimum is about -1.3
    env = algo.env
    x = jax.random.uniform(jax.random.PRNGKey(0), (1000, 1), minval=-1, maxval=1)
    opt = 0.0
    for _ in range(cfg.episode_length):
        x = x + env.step_size * env.optimal_action(x)
        opt += float(-jnp.abs(x).sum(-1).mean())
    print(f"point mass eval return: untrained {before:.2f}, trained {after:.2f}, optimal {opt:.2f}")
    assert after > before + 3.0
    assert after > 0.5 * (-10.0) and after > 3 * opt
