import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax.rollout import branched_rollout, rollout_length
from mbpo_jax.sac import SACConfig


@pytest.mark.parametrize(
    "schedule, epoch, expected",
    [
        ((20, 150, 1, 15), 0, 1),
        ((20, 150, 1, 15), 20, 1),
        ((20, 150, 1, 15), 85, 8),  # 1 + 65/130 * 14 = 8.0
        ((20, 150, 1, 15), 149, 14),
        ((20, 150, 1, 15), 150, 15),
        ((20, 150, 1, 15), 400, 15),
        ((20, 100, 1, 1), 50, 1),
        ((0, 0, 5, 5), 0, 5),
    ],
)
def test_rollout_length_schedule(schedule, epoch, expected):
    start, end, k0, k1 = schedule
    ref = int(np.floor(k0 + np.clip((epoch - start) / max(end - start, 1), 0, 1) * (k1 - k0)))
    assert ref == expected
    assert int(jax.jit(rollout_length, static_argnums=0)(schedule, jnp.int32(epoch))) == expected


@pytest.fixture
def setup(tiny_branching):
    def make():
        model, ms, sac, env_buf, model_buf = tiny_branching(
            2, 1, 3, (8,), SACConfig(hidden_sizes=(8,)), 1000
        )
        return model, ms, sac, sac.init(jax.random.PRNGKey(1)), env_buf, model_buf

    return make


MODES = ["random_elite", "stratified_elite"]


def _run(setup, term_fn, k, batch=16, mode="random_elite"):
    model, ms, sac, ss, env_buf, model_buf = setup()
    fn = jax.jit(
        lambda eb, mb, k: branched_rollout(
            model, ms, sac, ss.policy_params, eb, mb, term_fn, jax.random.PRNGKey(2),
            batch_size=batch, length=k, mode=mode,
        )
    )  # fmt: skip
    return fn(env_buf, model_buf, jnp.int32(k))


@pytest.mark.parametrize("mode", MODES)
def test_rollout_fills_batch_times_k_without_termination(setup, mode):
    never = lambda o, a, n: jnp.zeros(n.shape[:-1], bool)
    buf, m = _run(setup, never, 3, mode=mode)
    assert int(buf.size) == 16 * 3 and int(m.inserted) == 48 and int(m.length) == 3
    assert float(m.terminated) == 0.0
    # consecutive model steps chain: step i+1 starts where step i ended
    np.testing.assert_allclose(buf.data.obs[16:32], buf.data.next_obs[:16], rtol=1e-6)
    assert float(buf.data.terminal[:48].max()) == 0.0


def test_rollout_stops_at_termination(setup):
    always = lambda o, a, n: jnp.ones(n.shape[:-1], bool)
    buf, m = _run(setup, always, 5)
    # the terminating transition itself is kept (with terminal=1), nothing after it
    assert int(buf.size) == 16 and float(m.terminated) == 1.0
    np.testing.assert_array_equal(np.asarray(buf.data.terminal[:16]), 1.0)


@pytest.mark.parametrize("mode", MODES)
def test_rollout_partial_termination_counts(setup, mode):
    # terminate samples whose first next-obs coordinate is positive
    half = lambda o, a, n: n[..., 0] > 0
    buf, m = _run(setup, half, 4, mode=mode)
    alive_steps = np.asarray(buf.data.terminal[: int(buf.size)])
    assert int(m.inserted) == int(buf.size) < 16 * 4
    # every terminated rollout contributes exactly one terminal row
    assert int(alive_steps.sum()) == round(float(m.terminated) * 16)


def test_changing_k_does_not_recompile(setup):
    never = lambda o, a, n: jnp.zeros(n.shape[:-1], bool)
    model, ms, sac, ss, env_buf, model_buf = setup()
    traces = []

    @jax.jit
    def fn(mb, k):
        traces.append(1)
        return branched_rollout(
            model, ms, sac, ss.policy_params, env_buf, mb, never, jax.random.PRNGKey(0),
            batch_size=16, length=k,
        )[0]  # fmt: skip

    for k in (1, 2, 5):
        model_buf = fn(model_buf, jnp.int32(k))
    assert len(traces) == 1 and int(model_buf.size) == 16 * 8


def test_vmapped_rollout_writes_model_buffer_in_place(setup):
    # Under the seed vmap, a loop predicate that differs per seed (e.g. "any rollout alive")
    # makes the while body a select between old and new carries: all of D_model copied at
    # every model step (2.4 GiB a step for Hopper at 4 seeds). The compiled program must not
    # copy D_model's leaves.
    half = lambda o, a, n: n[..., 0] > 0
    model, ms, sac, ss, env_buf, model_buf = setup()
    two = lambda t: jax.tree.map(lambda x: jnp.stack([x, x]), t)

    def one(ms, pp, eb, mb, key, k):
        return branched_rollout(model, ms, sac, pp, eb, mb, half, key, batch_size=16, length=k)[0]

    fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, None)), donate_argnums=3)
    args = (two(ms), two(ss.policy_params), two(env_buf), two(model_buf))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    hlo = fn.lower(*args, keys, jnp.int32(4)).compile().as_text()
    obs_leaf = r"f32\[2,1000,2\]"  # D_model obs and next_obs: [seeds, capacity, O]
    assert re.search(obs_leaf, hlo), "the test's shape pattern no longer matches the program"
    assert not re.search(obs_leaf + r"\S* copy\(", hlo)
    # and it still runs: each seed's rollouts land in its own D_model
    out = fn(*args, keys, jnp.int32(4))
    assert out.size.shape == (2,) and int(out.size.min()) >= 16


def test_an_ensemble_without_a_reward_is_rewarded_by_the_environments_reward_fn(setup):
    import dataclasses

    from mbpo_jax.dynamics import DynamicsEnsemble

    model, _, sac, ss, env_buf, model_buf = setup()
    no_reward = DynamicsEnsemble(dataclasses.replace(model.config, learn_reward=False), 2, 1)
    state = no_reward.init(jax.random.PRNGKey(1))
    never = lambda o, a, n: jnp.zeros(n.shape[:-1], bool)
    reward_fn = lambda o, a, n: n[..., 0] - 2.0 * a[..., 0] + 0.5 * o[..., 1]

    def roll(reward_fn):
        return branched_rollout(
            no_reward, state, sac, ss.policy_params, env_buf, model_buf, never,
            jax.random.PRNGKey(2), batch_size=16, length=jnp.int32(2), reward_fn=reward_fn,
        )  # fmt: skip

    buf, m = jax.jit(lambda: roll(reward_fn))()
    d = jax.tree.map(lambda x: np.asarray(x[:32]), buf.data)
    assert int(buf.size) == 32 and not np.allclose(d.reward, 0.0)
    np.testing.assert_allclose(d.reward, reward_fn(d.obs, d.action, d.next_obs), rtol=1e-6)
    assert float(m.mean_reward) == pytest.approx(float(d.reward.mean()), rel=1e-5)
    with pytest.raises(ValueError, match=r"learns no reward .* pass reward_fn"):
        roll(None)
