"""MBPO end to end on the pure-JAX point mass (the `point_mass` preset: seconds per epoch on CPU).

One 2-seed run of 8 epochs is shared by the tests, so the epoch compiles once for S=2 and once
for the single-seed comparison.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import checkpoint
from mbpo_jax.config import preset
from mbpo_jax.mbpo import MBPO, commit

EPOCHS = 8


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


@pytest.fixture(scope="module")
def run():
    """Epoch 1 explores (random policy); epochs 2-8 learn, with k = 1, 2, 3, 3, ..."""
    algo = MBPO(preset("point_mass").validate())
    state = algo.init(seeds=[0, 1])
    states, metrics = [_copy(state)], []
    for _ in range(EPOCHS):
        state, m = algo.train_epoch(state)
        states.append(_copy(state))
        metrics.append(jax.device_get(m))
    return algo, states, metrics


def test_epochs_run_finite_and_compile_once(run):
    algo, _, metrics = run
    assert algo._train_epoch_jit._cache_size() == 1
    for m in metrics[1:]:
        for name, v in m.items():
            assert v.shape == (2,), name
            assert np.all(np.isfinite(v)), name
    # the exploration epoch neither fits the model nor updates SAC
    assert metrics[0]["model/fits"][0] == 0
    assert np.isnan(metrics[0]["rollout/length"][0]) and np.isnan(metrics[0]["sac/critic_loss"][0])


def test_buffer_sizes_and_schedule(run):
    algo, states, metrics = run
    cfg = algo.config
    np.testing.assert_array_equal(states[-1].seeds.env_buffer.size, [100 * EPOCHS] * 2)
    assert int(states[-1].step) == 100 * EPOCHS and int(states[-1].epoch) == EPOCHS
    # k follows the schedule (0, 2, 1, 3) over the learning epochs 0, 1, 2, ...
    assert [float(m["rollout/length"][0]) for m in metrics[1:5]] == [1.0, 2.0, 3.0, 3.0]
    assert [float(m["model/fits"][0]) for m in metrics[:3]] == [0, 2, 2]
    # the point mass never terminates: each fit inserts 256 * k rows into a ring of 256*3*2
    assert cfg.model_capacity == 256 * 3 * 2
    sizes = [int(s.seeds.model_buffer.size[0]) for s in states]
    assert sizes[:5] == [0, 0, 512, 1536, 1536]


def test_real_model_mix_in_sac_batches(run):
    algo, states, _ = run
    cfg = algo.config
    assert cfg.sac_real_batch == 6  # round(0.1 * 64)
    s = jax.tree.map(lambda x: x[0], states[-1].seeds)
    # mark the buffers so that each batch row tells where it came from
    mark = lambda buf, v: buf.replace(
        data=buf.data._replace(reward=jnp.full(buf.capacity, v, jnp.float32))
    )
    s = s.replace(env_buffer=mark(s.env_buffer, 1.0), model_buffer=mark(s.model_buffer, -1.0))
    rewards = np.asarray(algo.sac_batches(s, jax.random.PRNGKey(0)).reward)
    assert rewards.shape == (cfg.num_sac_updates, cfg.sac.batch_size)
    np.testing.assert_array_equal((rewards > 0).sum(axis=1), 6)
    np.testing.assert_array_equal((rewards < 0).sum(axis=1), 58)


def test_seeds_differ_and_seed0_equals_single_run(run):
    algo, states, _ = run
    p = jax.tree.leaves(states[3].seeds.sac.policy_params)
    assert not np.allclose(p[0][0], p[0][1])
    single = MBPO(algo.config)
    state = single.init(seeds=[0])
    for _ in range(3):
        state, _ = single.train_epoch(state)
    for a, b in zip(jax.tree.leaves(state.seeds), jax.tree.leaves(states[3].seeds), strict=True):
        np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), rtol=1e-5, atol=1e-5)


def test_resume_continues_exactly(run, tmp_path):
    algo, states, metrics = run
    checkpoint.save(str(tmp_path), 2, states[2])
    step, restored = checkpoint.restore(str(tmp_path), algo.init(seeds=[0, 1]))
    assert step == 2
    restored, _ = algo.train_epoch(commit(restored))
    restored, m4 = algo.train_epoch(restored)
    assert algo._train_epoch_jit._cache_size() == 1  # a resumed state reuses the program
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(states[4]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name, v in m4.items():
        np.testing.assert_array_equal(v, metrics[3][name], err_msg=name)


def test_learns_point_mass_better_than_random(run):
    algo, states, _ = run
    key = jax.random.PRNGKey(7)
    r0 = algo.evaluate(states[0], key)
    r1 = algo.evaluate(states[-1], key)
    assert r0.shape == (2, algo.config.eval_episodes)
    np.testing.assert_array_equal(r1, algo.evaluate(states[-1], key))  # deterministic
    # the exact optimum and a uniform random policy on the same start states
    env = algo.env
    x = jax.random.uniform(jax.random.PRNGKey(0), (4096, 1), minval=-1, maxval=1)
    xr, opt, rnd = x, 0.0, 0.0
    for t in range(algo.config.episode_length):
        x = x + env.step_size * env.optimal_action(x)
        noise = jax.random.uniform(jax.random.PRNGKey(t), x.shape, minval=-1, maxval=1)
        xr = xr + env.step_size * noise
        opt += float(-jnp.abs(x).sum(-1).mean())
        rnd += float(-jnp.abs(xr).sum(-1).mean())
    after = np.asarray(r1.mean(axis=1))
    print(f"point mass: random {rnd:.2f}, optimal {opt:.2f}, untrained {r0.mean(1)}, "
          f"trained {after} after {EPOCHS * 100} steps")  # fmt: skip
    # every seed closes at least 40% of the gap between random and optimal (seen: 70%, 50%)
    assert np.all(after > rnd + 0.4 * (opt - rnd))


@pytest.mark.parametrize("name", ["hopper-cpu-quick"])
def test_mjx_epoch_traces_with_stable_structure(name):
    """The epoch traces on a real MJX env (2 seeds) and returns a state of the same structure,
    so the second epoch reuses the compiled program. Tracing only: no XLA compile."""
    import dataclasses

    cfg = dataclasses.replace(preset(name), rollout_batch_size=64).validate()
    algo = MBPO(cfg)
    with jax.checking_leaks():  # the env must not be built inside the jitted init
        state = algo.init(seeds=[0, 1])
    algo.env.reset(jax.random.PRNGKey(0))
    new_state, metrics = jax.eval_shape(algo._train_epoch, state)
    assert jax.tree.structure(new_state) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(new_state), jax.tree.leaves(state), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert metrics["train/return"].shape == (2,)
