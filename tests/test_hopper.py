"""Hopper: shapes under jit/vmap/scan, determinism, reset bounds, reward_fn/termination_fn on
real transitions, and the resampling training wrapper.

One compiled rollout (a `lax.scan` over the training wrapper's step) serves most tests, since an
MJX compile costs ~15-40 s on the CI CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

B, T, EPISODE = 16, 24, 8
# a narrow healthy angle makes some episodes terminate within a few steps, so one short rollout
# shows terminations and truncations side by side
ANGLE = (-0.05, 0.05)


@pytest.fixture(scope="module")
def env():
    return envs.make("hopper", healthy_angle_range=ANGLE)


@pytest.fixture(scope="module")
def rollout(env, jit_many_steps):
    """A T-step rollout of B training envs under random actions (one jit of lax.scan, compiled
    for running: the tests run it twice)."""
    train_env = envs.wrap_for_training(env, episode_length=EPISODE)

    @jit_many_steps
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = train_env.reset(jax.random.split(k_reset, B))

        def body(state, k):
            action = jax.random.uniform(k, (B, env.action_size), minval=-1.0, maxval=1.0)
            nxt = train_env.step(state, action)
            out = {
                "obs": state.obs,
                "action": action,
                "reward": nxt.reward,
                "done": nxt.done,
                "truncation": nxt.info["truncation"],
                "final_obs": nxt.info["final_obs"],
                "next_obs": nxt.obs,
                "x_velocity": nxt.metrics["x_velocity"],
            }
            return nxt, out

        _, traj = jax.lax.scan(body, state, jax.random.split(k_act, T))
        return state, traj

    first, traj = run(jax.random.PRNGKey(0))
    return run, first, jax.tree.map(np.asarray, traj)


def test_sizes(env):
    assert env.observation_size == 11
    assert env.action_size == 3
    assert env.dt == pytest.approx(0.008)


def test_shapes_and_dtypes(env, rollout):
    _, first, traj = rollout
    assert first.obs.shape == (B, 11) and first.obs.dtype == jnp.float32
    assert traj["obs"].shape == (T, B, 11) and traj["obs"].dtype == np.float32
    assert traj["reward"].shape == (T, B) and traj["reward"].dtype == np.float32
    assert traj["done"].shape == (T, B) and traj["done"].dtype == np.float32
    assert traj["final_obs"].shape == (T, B, 11)
    assert np.isfinite(traj["obs"]).all()


def test_deterministic_for_a_key(rollout):
    run, first, traj = rollout
    first2, traj2 = run(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(first.obs, first2.obs)
    np.testing.assert_array_equal(traj["final_obs"], np.asarray(traj2["final_obs"]))
    # different keys, different initial states
    assert len({tuple(np.round(o, 7)) for o in np.asarray(first.obs)}) == B


def test_reset_bounds(env, rollout):
    _, first, _ = rollout
    qpos = np.asarray(first.pipeline_state.qpos)
    qvel = np.asarray(first.pipeline_state.qvel)
    qpos0 = env.mj_model.qpos0
    s = env.reset_noise_scale
    assert np.all(np.abs(qpos - qpos0) <= s + 1e-6)
    assert np.all(np.abs(qvel) <= s + 1e-6)
    # uniform, not a point: the noise fills most of its interval (fails w.p. 0.9^96 ~ 4e-5)
    assert np.abs(qpos - qpos0).max() > 0.9 * s
    np.testing.assert_allclose(np.asarray(first.obs), np.concatenate([qpos[:, 1:], qvel], 1))


def test_termination_and_truncation_reported_separately(rollout):
    _, _, traj = rollout
    done = traj["done"] > 0
    trunc = traj["truncation"] > 0
    terminated = done & ~trunc
    assert terminated.any(), "expected some terminations with the narrow healthy angle"
    assert trunc.any(), "expected some time-limit truncations"
    assert not (trunc & ~done).any()
    # a truncation happens exactly at the time limit of an episode that did not terminate
    for b in range(B):
        steps = 0
        for t in range(T):
            steps += 1
            assert bool(trunc[t, b]) == (steps == EPISODE and not terminated[t, b])
            if done[t, b]:
                steps = 0


def test_final_obs_and_fresh_resets(env, rollout):
    _, _, traj = rollout
    done = traj["done"] > 0
    # where the episode continues, final_obs is the observation carried on
    np.testing.assert_array_equal(traj["final_obs"][~done], traj["next_obs"][~done])
    # where it ended, final_obs is the state reached (unhealthy iff terminated) and obs is a
    # fresh reset state
    term_from_obs = np.asarray(env.termination_fn(traj["obs"], traj["action"], traj["final_obs"]))
    np.testing.assert_array_equal(term_from_obs, done & ~(traj["truncation"] > 0))
    fresh = traj["next_obs"][done]
    s = env.reset_noise_scale
    assert np.all(np.abs(fresh[:, 5:]) <= s + 1e-6)  # velocities
    assert np.all(np.abs(fresh[:, 0] - 1.25) <= s + 1e-6)  # height
    assert not np.allclose(fresh, traj["final_obs"][done])
    # each reset is a new draw
    assert len({tuple(np.round(o, 7)) for o in fresh}) == len(fresh)


def test_reward_and_termination_fns_on_real_transitions(env, rollout):
    _, _, traj = rollout
    obs, action, next_obs = traj["obs"], traj["action"], traj["final_obs"]
    terminated = (traj["done"] > 0) & ~(traj["truncation"] > 0)
    np.testing.assert_array_equal(env.termination_fn(obs, action, next_obs), terminated)
    r_fn = np.asarray(env.reward_fn(obs, action, next_obs))
    # the exact part (healthy bonus - control cost) matches; the forward term is approximated
    forward_err = (r_fn - traj["reward"]) - (next_obs[..., 5] - traj["x_velocity"])
    np.testing.assert_allclose(forward_err, 0.0, atol=1e-5)
    err = np.abs(r_fn - traj["reward"])
    print(
        f"\n[hopper] reward_fn vs simulator on {err.size} transitions: forward velocity "
        f"approximation (end-of-step qvel[0] vs (x1 - x0) / dt) |err| mean {err.mean():.3f}, "
        f"max {err.max():.3f}; reward scale mean |r| {np.abs(traj['reward']).mean():.3f}"
    )
    assert err.mean() < 0.25


def test_set_solver_caps_the_mjx_model_and_rejects_zero():
    env = envs.make("hopper").set_solver(2, 3)
    assert (int(env.mjx_model.opt.iterations), int(env.mjx_model.opt.ls_iterations)) == (2, 3)
    assert env.physics == "solver 2:3"
    with pytest.raises(ValueError, match="solver caps must be >= 1"):
        env.set_solver(0, 3)


def test_physics_solver_mode_caps_at_the_models_own_options():
    env = envs.make("hopper", physics="solver 4:1")
    assert (int(env.mjx_model.opt.iterations), int(env.mjx_model.opt.ls_iterations)) == (4, 1)
    assert env.physics == "solver 4:1"
    # never above Gymnasium's own 100 / 50
    env = envs.make("hopper", physics="solver 500:2")
    assert (int(env.mjx_model.opt.iterations), int(env.mjx_model.opt.ls_iterations)) == (100, 2)
    assert envs.solver_caps("fast") == (4, 8) and envs.solver_caps("faithful") is None


@pytest.mark.parametrize("bad", ["exact", "solver 0:1", "solver 4", "solver a:b", "solver 4:-1"])
def test_unknown_physics_names_the_valid_forms(bad):
    with pytest.raises(ValueError, match=r"unknown physics .*valid: faithful, fast"):
        envs.make("hopper", physics=bad)
