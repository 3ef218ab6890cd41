"""HalfCheetah and its backflip variant: shapes under jit/vmap/scan, determinism, reset
distribution, reward_fn/termination_fn on real transitions, and the sign of the flip reward.

Both tasks share the dynamics, so one compiled rollout of the flip env also checks the run
task's reward function (from the finite-difference x-velocity it records in `metrics`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.half_cheetah import backflip_sign

B, T = 8, 20


@pytest.fixture(scope="module")
def flip():
    return envs.make("halfcheetah_flip")


@pytest.fixture(scope="module")
def run_env():
    return envs.make("halfcheetah")


@pytest.fixture(scope="module")
def rollout(flip):
    """T steps of B flip envs under random actions, one jit of lax.scan."""
    step = jax.vmap(flip.step)

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(flip.reset)(jax.random.split(k_reset, B))

        def body(state, k):
            action = jax.random.uniform(k, (B, flip.action_size), minval=-1.0, maxval=1.0)
            nxt = step(state, action)
            out = {
                "obs": state.obs,
                "action": action,
                "next_obs": nxt.obs,
                "reward": nxt.reward,
                "done": nxt.done,
                "x_velocity": nxt.metrics["x_velocity"],
                "rooty_before": state.pipeline_state.qpos[:, 2],
                "rooty_after": nxt.pipeline_state.qpos[:, 2],
                "rooty_velocity_after": nxt.pipeline_state.qvel[:, 2],
                "backflip_angle": nxt.metrics["backflip_angle"],
            }
            return nxt, out

        _, traj = jax.lax.scan(body, state, jax.random.split(k_act, T))
        return jax.tree.map(lambda x: x, traj)

    return run, jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))


def test_sizes(run_env, flip):
    for env in (run_env, flip):
        assert env.observation_size == 17
        assert env.action_size == 6
        assert env.dt == pytest.approx(0.05)


def test_shapes_dtypes_and_determinism(rollout):
    run, traj = rollout
    assert traj["obs"].shape == (T, B, 17) and traj["obs"].dtype == np.float32
    assert traj["reward"].shape == (T, B) and traj["reward"].dtype == np.float32
    assert traj["done"].shape == (T, B) and not traj["done"].any()
    assert np.isfinite(traj["next_obs"]).all()
    again = run(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(traj["next_obs"], np.asarray(again["next_obs"]))


def test_reset_distribution(run_env):
    # only what the test reads leaves the program, so XLA drops reset's forward pass (whose
    # results nothing here reads): 4 s to compile instead of 15 on the CI CPU
    @jax.jit
    def reset(keys):
        state = jax.vmap(run_env.reset)(keys)
        return state.pipeline_state.qpos, state.pipeline_state.qvel, state.obs

    qpos, qvel, obs = map(np.asarray, reset(jax.random.split(jax.random.PRNGKey(1), 512)))
    s = run_env.reset_noise_scale
    assert np.all(np.abs(qpos - run_env.mj_model.qpos0) <= s + 1e-6)
    assert np.abs(qpos).max() > 0.9 * s
    # qvel ~ 0.1 N(0, 1): sample std within ~10% of 0.1 on 512 x 9 draws
    assert abs(qvel.std() - s) < 0.01 and abs(qvel.mean()) < 0.01
    np.testing.assert_allclose(obs, np.concatenate([qpos[:, 1:], qvel], 1))


def test_reward_fns_on_real_transitions(rollout, run_env, flip):
    _, traj = rollout
    obs, action, next_obs = traj["obs"], traj["action"], traj["next_obs"]
    # flip reward: exact (the rooty angle before and after the step is observed)
    np.testing.assert_allclose(flip.reward_fn(obs, action, next_obs), traj["reward"], atol=1e-5)
    assert not np.asarray(flip.termination_fn(obs, action, next_obs)).any()
    assert not np.asarray(run_env.termination_fn(obs, action, next_obs)).any()
    # run reward: Gymnasium's is the finite difference (x1 - x0) / dt; reward_fn only sees the
    # velocities at the start and end of the step and uses their mean (trapezoid)
    ctrl = 0.1 * np.sum(action**2, axis=-1)
    true_run = traj["x_velocity"] - ctrl
    err = np.abs(np.asarray(run_env.reward_fn(obs, action, next_obs)) - true_run)
    end_only = np.abs(next_obs[..., 8] - traj["x_velocity"])  # the alternative approximation
    print(
        f"\n[halfcheetah] reward_fn forward-velocity approximation on {err.size} random-action "
        f"transitions: trapezoid |err| mean {err.mean():.3f}, 95% {np.quantile(err, 0.95):.3f}, "
        f"max {err.max():.3f} (end-of-step velocity only: mean {end_only.mean():.3f}); "
        f"|x velocity| mean {np.abs(traj['x_velocity']).mean():.3f}"
    )
    assert err.mean() < 0.3
    assert err.mean() < end_only.mean()


def test_flip_reward_is_the_rotation_over_the_step(rollout, flip):
    """The flip term is -(rooty_after - rooty_before) / dt, so a return sums to the net
    backflip rotation / dt; the end-of-step velocity, sampled once a step, is not that."""
    _, traj = rollout
    ctrl = 0.1 * np.sum(traj["action"].astype(np.float64) ** 2, axis=-1)
    turned = traj["rooty_after"].astype(np.float64) - traj["rooty_before"]
    np.testing.assert_allclose(traj["reward"], -turned / flip.dt - ctrl, atol=2e-4)
    # the steps chain, so the episode's rotation terms telescope to its net rotation
    np.testing.assert_allclose(traj["rooty_before"][1:], traj["rooty_after"][:-1])
    net = -(traj["rooty_after"][-1].astype(np.float64) - traj["rooty_before"][0]) / flip.dt
    np.testing.assert_allclose((traj["reward"] + ctrl).sum(0), net, rtol=1e-4, atol=2e-2)
    np.testing.assert_allclose(traj["backflip_angle"], -traj["rooty_after"])
    # under random actions the sampled velocity misses the step's mean rate by a lot
    sampled = -traj["rooty_velocity_after"]
    gap = np.abs(sampled - (-turned / flip.dt))
    print(
        f"\n[halfcheetah_flip] end-of-step rooty velocity against the step's rotation rate on "
        f"{gap.size} random-action steps: |gap| mean {gap.mean():.3f}, max {gap.max():.3f}; "
        f"|rate| mean {np.abs(turned / flip.dt).mean():.3f}"
    )
    assert gap.mean() > 0.05


def test_flip_sign_from_model(flip):
    """Negative rooty rotation lifts the nose: float64 MuJoCo forward kinematics."""
    assert backflip_sign(flip.mj_model) == -1.0
    m = flip.mj_model
    d = mujoco.MjData(m)
    head = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "head")
    d.qpos[2] = -0.3
    mujoco.mj_forward(m, d)
    z_nose_up = d.geom_xpos[head, 2]
    d.qpos[2] = 0.0
    mujoco.mj_forward(m, d)
    assert z_nose_up > d.geom_xpos[head, 2] + 0.1


def test_backward_spin_scores_positive(flip):
    """A root spinning backwards (nose up, CCW from the camera) is rewarded, forwards penalised."""
    n = 4
    qpos = jnp.tile(jnp.asarray(flip.mj_model.qpos0, jnp.float32), (n, 1)).at[:, 1].set(1.0)
    spin = jnp.array([-5.0, -2.0, 2.0, 5.0])  # rooty velocity; airborne so the spin persists
    qvel = jnp.zeros((n, 9)).at[:, 2].set(spin)
    # one program (an eager MJX forward costs ~40 s on CPU; reset_to and step jitted apart
    # compile in 24 s, together in 18)
    nxt = jax.jit(
        lambda q, v: jax.vmap(flip.step)(jax.vmap(flip.reset_to)(q, v), jnp.zeros((n, 6)))
    )(qpos, qvel)
    reward = np.asarray(nxt.reward)
    print(f"\n[halfcheetah_flip] rooty velocity {np.asarray(spin)} -> reward {reward}")
    assert (reward[:2] > 1.0).all() and (reward[2:] < -1.0).all()
    # and the backward spinners did pitch nose up (torso angle decreased)
    pitch = np.asarray(nxt.pipeline_state.qpos[:, 2])
    assert (pitch[:2] < 0).all() and (pitch[2:] > 0).all()
    head = mujoco.mj_name2id(flip.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "head")
    torso = mujoco.mj_name2id(flip.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    xpos = np.asarray(nxt.pipeline_state.geom_xpos)
    nose_height = xpos[:, head, 2] - xpos[:, torso, 2]
    assert (nose_height[:2] > nose_height[2:].max()).all()
