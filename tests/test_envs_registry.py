import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs


def test_unknown_name_lists_valid():
    with pytest.raises(ValueError, match=r"valid: .*hopper"):
        envs.make("hoppr")


def test_unknown_option_lists_valid():
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['bogus'\]"):
        envs.make("point_mass", bogus=1)


def test_point_mass_optimal_action_is_greedy_optimum():
    env = envs.make("point_mass", dim=2)
    s = env.reset(jax.random.PRNGKey(0))
    a = env.optimal_action(s.obs)
    s2 = env.step(s, a)
    # any other action in the box does no better on this step
    others = jax.random.uniform(jax.random.PRNGKey(1), (256, 2), minval=-1, maxval=1)
    r_others = env.reward_fn(s.obs[None], others, s.obs[None] + env.step_size * others)
    assert float(s2.reward) >= float(r_others.max()) - 1e-6


def test_training_wrapper_resamples_and_reports_final_obs():
    env = envs.wrap_for_training(envs.make("point_mass"), episode_length=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    state = jax.jit(env.reset)(keys)
    step = jax.jit(env.step)
    first = state.obs
    starts = [np.asarray(first)]
    for t in range(6):
        prev = state.obs
        state = step(state, jnp.ones((4, 1)))
        np.testing.assert_allclose(state.info["final_obs"], prev + 0.1, rtol=1e-6)
        if t in (2, 5):
            assert bool(jnp.all(state.done == 1))
            assert bool(jnp.all(state.info["truncation"] == 1))
            starts.append(np.asarray(state.obs))
        else:
            assert bool(jnp.all(state.done == 0))
    # three different episode starts per env: re-sampled, not restored
    assert len({tuple(s.ravel().round(6)) for s in starts}) == 3


def test_registered_with_brax():
    from brax import envs as brax_envs

    env = brax_envs.get_environment("point_mass", dim=3)
    assert env.observation_size == 3
