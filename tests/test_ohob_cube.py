"""Tests of envs/ohob_cube.py and scripts/ohob_controller.py.

MJX compiles slowly on CPU (tens of seconds per function), so every physics test shares one
jitted batched `env.step` of one batch size, on states placed by `placed` (cheap: no physics);
only the controller test compiles a second function (its scan, which includes `env.reset`).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from mujoco import mjx

import envs
from envs.ohob_cube import INCH, OHOBCube
from scripts.ohob_controller import PDGains, evaluate

B = 16  # batch of every jitted step (one compile)
G = 9.81


@pytest.fixture(scope="module")
def env() -> OHOBCube:
    return envs.make("ohob_cube")


@pytest.fixture(scope="module")
def fns(env, jit_many_steps):
    def init(obs):
        # what env.state_from_obs builds, minus its mjx.forward (which would cost one more
        # compile): mjx.step recomputes every derived quantity from (qpos, qvel) anyway
        qpos, qvel = env.obs_to_q(obs)
        data = mjx.make_data(env.mjx_model).replace(qpos=qpos, qvel=qvel)
        zero = jnp.float32(0.0)
        metrics = {"distance": zero, "captured": zero}
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics=metrics)

    # the step runs hundreds of times across the tests: compiled for running (conftest.py)
    return jax.jit(jax.vmap(init)), jit_many_steps(jax.vmap(env.step))


def placed(init, obs):
    """States with the given observations [B, 8]."""
    return init(jnp.asarray(obs, jnp.float32))


def random_starts(env, init, seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    return init(jax.vmap(env.sample_initial_obs)(keys))


def obs_rows(**kw):
    """[B, 8] observations: the named entries (lists of length <= B) on the first rows, zero
    elsewhere; the remaining rows hold the ball at rest at (0.5, -0.5), level plate."""
    names = ["x", "xdot", "thy", "thy_dot", "y", "ydot", "thx", "thx_dot"]
    obs = np.zeros((B, 8), np.float32)
    obs[:, 0], obs[:, 4] = 0.5, -0.5
    n = max(len(v) for v in kw.values())
    obs[:n, [0, 4]] = 0.0
    for k, v in kw.items():
        obs[: len(v), names.index(k)] = v
    return obs


def reward_np(obs, action, next_obs, final_reward=100.0, hole=3 / 32):
    """The paper's reward, computed independently in numpy (float64)."""
    obs, action, next_obs = (np.asarray(a, np.float64) for a in (obs, action, next_obs))
    a = np.clip(action, -1, 1)
    r_mat = np.diag([0.0201, 0.0201])
    c_p, c_v, c_t, c_w = 1.04, 0.0001, 1.2538, 0.0004
    q_mat = np.diag([c_p, c_v, c_t, c_w, c_p, c_v, c_t, c_w])
    cost = np.einsum("bi,ij,bj->b", a, r_mat, a) + np.einsum("bi,ij,bj->b", obs, q_mat, obs)
    captured = next_obs[:, 0] ** 2 + next_obs[:, 4] ** 2 < hole**2
    return final_reward * captured - cost, captured


def test_shapes_and_options(env):
    assert env.observation_size == 8
    assert env.action_size == 2
    assert env.dt == pytest.approx(0.02)
    assert OHOBCube.episode_length == 500
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (8,) and state.reward.shape == () and state.done.shape == ()
    step = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((2,), jnp.float32))
    assert step.obs.shape == (8,)
    with pytest.raises(ValueError, match="hole_radius"):
        envs.make("ohob_cube", hole_radius=-1.0)
    # r_K is an option; reward_fn is pure, so no physics is needed to check it
    other = envs.make("ohob_cube", final_reward=5.0)
    on_hole = jnp.zeros((1, 8))
    assert float(other.reward_fn(on_hole, jnp.zeros((1, 2)), on_hole)[0]) == pytest.approx(5.0)


def test_reset_distribution(env):
    keys = jax.random.split(jax.random.PRNGKey(1), 2048)
    sample = jax.jit(jax.vmap(env.sample_initial_obs))
    obs = np.asarray(sample(keys))
    np.testing.assert_array_equal(obs, np.asarray(sample(keys)))  # deterministic
    x, y = obs[:, 0], obs[:, 4]
    w = 0.75 - 1 / 16  # plate half-width minus ball radius, inches
    assert env.half_width == pytest.approx(w)
    assert np.all(np.abs(x) <= w) and np.all(np.abs(y) <= w)
    assert np.all(x**2 + y**2 >= env.hole_radius**2)  # outside the hole
    assert np.abs(x).max() > 0.9 * w and np.abs(y).max() > 0.9 * w  # the whole workspace
    assert np.all(obs[:, [1, 5]] == 0)  # ball at rest
    assert np.all(np.abs(obs[:, [2, 3, 6, 7]]) <= 0.05)  # plate near level
    assert len(np.unique(obs, axis=0)) == len(obs)


def test_obs_is_the_full_state(env):
    obs = np.random.default_rng(0).uniform(-0.5, 0.5, (B, 8)).astype(np.float32)
    qpos, qvel = env.obs_to_q(obs)
    np.testing.assert_allclose(env.q_to_obs(qpos, qvel), obs, rtol=1e-6)
    # the ball's slides are in metres along the plate axes; the obs is in inches
    np.testing.assert_allclose(qpos[:, 2], obs[:, 0] * INCH, rtol=1e-6)
    np.testing.assert_allclose(qvel[:, 3], obs[:, 5] * INCH, rtol=1e-6)
    # state_from_obs / reset (with mjx.forward) only traced here: the controller test runs them
    state = jax.eval_shape(env.state_from_obs, jax.ShapeDtypeStruct((8,), jnp.float32))
    assert state.obs.shape == (8,)


def test_tilt_signs(env, fns):
    init, step = fns
    tilt = 0.1
    # rows 0-1: +-theta_y, ball at x = -+0.4; rows 2-3: +-theta_x; rows 4-7: torques, level
    # plate, ball on the torqued axis' perpendicular so its weight exerts no cross-axis torque
    obs = obs_rows(
        x=[-0.4, 0.4, 0, 0, 0.4, 0.4, 0, 0],
        y=[0, 0, 0.4, -0.4, 0, 0, 0.4, 0.4],
        thy=[tilt, -tilt, 0, 0, 0, 0, 0, 0],
        thx=[0, 0, tilt, -tilt, 0, 0, 0, 0],
    )
    action = np.zeros((B, 2), np.float32)
    action[4:8] = [[1, 0], [-1, 0], [0, 1], [0, -1]]
    nxt = np.asarray(step(placed(init, obs), jnp.asarray(action)).obs)
    # rolling ball: a = 5/7 g sin(tilt) (a little less as the springs level the plate)
    dv = 5 / 7 * G * np.sin(tilt) * env.dt / INCH
    xdot, ydot = nxt[:8, 1], nxt[:8, 5]
    np.testing.assert_allclose(xdot[:2], [dv, -dv], rtol=0.05)  # +theta_y -> toward +x
    np.testing.assert_allclose(ydot[2:4], [-dv, dv], rtol=0.05)  # +theta_x -> toward -y
    assert np.all(np.abs(ydot[:2]) < 1e-3 * dv) and np.all(np.abs(xdot[2:4]) < 1e-3 * dv)
    # tau_y = a[0] turns theta_y, tau_x = a[1] turns theta_x, both positively
    thy_dot, thx_dot = nxt[4:8, 3], nxt[4:8, 7]
    assert thy_dot[0] > 0 > thy_dot[1] and thx_dot[2] > 0 > thx_dot[3]
    assert np.all(np.abs(thx_dot[:2]) < 1e-3) and np.all(np.abs(thy_dot[2:]) < 1e-3)


def test_capture_pays_final_reward_and_terminates(env, fns):
    init, step = fns
    # rows 0-1: at rest over the hole; 2: rolling into it; 3: rolling past it in one step;
    # 4-7: at rest outside it
    obs = obs_rows(
        x=[0.05, 0.0, 0.2, 0.1, 0.2, 0.0, -0.3, 0.6],
        y=[0.02, -0.08, 0.0, 0.0, 0.0, 0.2, 0.1, -0.6],
        xdot=[0, 0, -8.0, -15.0, 0, 0, 0, 0],
    )
    state = placed(init, obs)
    nxt = step(state, jnp.zeros((B, 2)))
    expected, captured = reward_np(obs, np.zeros((B, 2)), nxt.obs)
    np.testing.assert_array_equal(captured, [1, 1, 1] + [0] * (B - 3))
    np.testing.assert_array_equal(np.asarray(nxt.done), captured.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(nxt.metrics["captured"]), captured)
    np.testing.assert_allclose(nxt.reward, expected, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(nxt.reward)[:3] > 99.0)


def test_reward_matches_formula_on_random_states(env, fns):
    init, step = fns
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (B, 8)) * [0.65, 10, 0.4, 3, 0.65, 10, 0.4, 3]
    obs[:3, [0, 4]] = rng.uniform(-0.05, 0.05, (3, 2))  # some start over the hole
    obs[:3, [1, 5]] = 0.0
    action = rng.uniform(-1.5, 1.5, (B, 2)).astype(np.float32)  # beyond the box: clipped
    state = placed(init, obs)
    obs = np.asarray(state.obs)
    nxt = step(state, jnp.asarray(action))
    expected, captured = reward_np(obs, action, nxt.obs)
    assert 0 < captured.sum() < B
    np.testing.assert_allclose(nxt.reward, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(env.reward_fn(obs, action, nxt.obs), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(env.termination_fn(obs, action, nxt.obs), captured)


def _roll(step, state, actions):
    obs, rewards, dones = [state.obs], [], []
    for a in actions:
        state = step(state, a)
        obs.append(state.obs)
        rewards.append(state.reward)
        dones.append(state.done)
    return np.stack(obs), np.stack(rewards), np.stack(dones)


def test_walls_hold_under_random_and_extreme_actions(env, fns):
    init, step = fns
    T, half = 1000, B // 2
    rng = np.random.default_rng(3)
    random_a = rng.uniform(-1, 1, (T, half, 2))
    # constant corners, bang-bang near the plate's 0.5 s period and faster, random signs
    t = np.arange(T)[:, None]
    sq = lambda period: np.where((t // (period // 2)) % 2 == 0, 1.0, -1.0)
    extreme = [
        np.ones((T, 2)),
        -np.ones((T, 2)),
        np.concatenate([np.ones((T, 1)), -np.ones((T, 1))], 1),
        np.concatenate([sq(26), sq(26)], 1),
        np.concatenate([sq(26), -sq(26)], 1),
        np.concatenate([sq(10), sq(14)], 1),
        np.concatenate([sq(50), sq(6)], 1),
        rng.choice([-1.0, 1.0], (T, 2)),
    ]
    extreme = np.stack(extreme[:half], axis=1)
    # one batch: rows [0, half) random actions, [half, B) extreme ones
    actions = np.concatenate([random_a, extreme], axis=1).astype(np.float32)
    obs, rewards, dones = _roll(step, random_starts(env, init, 4), jnp.asarray(actions))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
    w = env.half_width
    # the walls' inner faces are at 0.75 in and the ball centre touches them at w = 0.6875 in;
    # the soft limits allow < 1 mm of penetration, so the ball stays well inside the cube
    assert np.abs(obs[:, :, [0, 4]]).max() < w + 0.04
    assert np.abs(obs[:, :, [2, 6]]).max() < 0.5 + 0.05  # the gimbal's stops
    # the extreme actions do reach the walls and the stops, so the bounds were exercised
    assert np.abs(obs[:, half:, [0, 4]]).max() > w - 0.01
    assert np.abs(obs[:, half:, [2, 6]]).max() > 0.3
    # reward_fn / termination_fn agree with env.step on these real transitions
    a = np.clip(actions, -1, 1)
    np.testing.assert_allclose(env.reward_fn(obs[:-1], a, obs[1:]), rewards, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(env.termination_fn(obs[:-1], a, obs[1:]), dones > 0)


def test_determinism(env, fns):
    init, step = fns
    actions = jnp.asarray(np.random.default_rng(6).uniform(-1, 1, (20, B, 2)), jnp.float32)
    runs = [_roll(step, random_starts(env, init, 7), actions)[0] for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])


def test_pd_controller_captures_most_episodes(env):
    result = evaluate(env, jax.random.PRNGKey(0), num_episodes=16, num_steps=150, gains=PDGains())
    assert result.success_rate >= 0.8
    assert np.all(np.asarray(result.steps)[np.asarray(result.captured)] <= 150)
    # a captured episode's return includes r_K and only a few steps of cost
    assert float(jnp.max(result.returns)) > 50
