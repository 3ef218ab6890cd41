"""HalfCheetah on MJX, faithful to Gymnasium's `HalfCheetah-v5`, and its backflip variant.

Model: Gymnasium's own `half_cheetah.xml` (Euler, timestep 0.01 s), frame skip 5, dt = 0.05 s.
Observation (17,): `qpos[1:]` (rootz, rooty, 6 joint angles) and `qvel` (9).
Never terminates. Reset: `qpos0 + U(-0.1, 0.1)` on qpos, `0.1 N(0, 1)` on qvel.

- `HalfCheetah` (`halfcheetah`): reward `(x_after - x_before) / dt - 0.1 |a|^2` (Gymnasium's).
- `HalfCheetahFlip` (`halfcheetah_flip`): the "roll"/flip task of the paper (after MAX's flipping
  task), reward = the root's rotation in the *backflip* direction over the step / dt -
  0.1 |a|^2, so an episode's return is its net rotation (not an end-of-step velocity sample).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs.base import MjxEnv, gymnasium_asset

# obs layout: qpos[1:] occupies 0..7, qvel 8..16
_NQ_OBS = 8
_OBS_ROOTY = 1  # qpos[2], the rooty hinge angle (MuJoCo does not wrap a hinge's angle)
_OBS_XVEL = _NQ_OBS + 0  # qvel[0], root x velocity


class HalfCheetah(MjxEnv):
    """Gymnasium HalfCheetah-v5 on MJX. Keyword arguments and defaults are Gymnasium's.

    Args:
        physics: "faithful" (Gymnasium's solver settings) or "fast" (see `envs.base`).
        frame_skip: physics steps per environment step.
        forward_reward_weight: weight of the forward velocity.
        ctrl_cost_weight: weight of |a|^2.
        reset_noise_scale: half-width of the uniform qpos noise and std of the qvel noise.
    """

    def __init__(
        self,
        physics: str = "faithful",
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
    ):
        mj_model = mujoco.MjModel.from_xml_path(gymnasium_asset("half_cheetah.xml"))
        super().__init__(mj_model, frame_skip=frame_skip, physics=physics)
        self.forward_reward_weight = float(forward_reward_weight)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.reset_noise_scale = float(reset_noise_scale)
        self._init_qpos = jnp.asarray(mj_model.qpos0, dtype=jnp.float32)

    # --- Brax Env interface -------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """Random initial state. rng: key [2]; obs [17]."""
        k_pos, k_vel = jax.random.split(rng)
        s = self.reset_noise_scale
        qpos = self._init_qpos + jax.random.uniform(
            k_pos, (self._mj_model.nq,), minval=-s, maxval=s
        )
        qvel = s * jax.random.normal(k_vel, (self._mj_model.nv,))
        return self.reset_to(qpos, qvel)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array) -> State:
        """State with the given qpos [9] and qvel [9] (as Gymnasium's `set_state`)."""
        data = self._init_data(qpos.astype(jnp.float32), qvel.astype(jnp.float32))
        zero = jnp.float32(0.0)
        return State(
            pipeline_state=data,
            obs=self._obs(data),
            reward=zero,
            done=zero,
            metrics=self._metrics(data, zero, zero, zero),
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One environment step (frame_skip physics steps). action [6] -> obs [17]."""
        data0 = state.pipeline_state
        data = self._physics_step(data0, action)
        # Gymnasium's forward velocity is the finite difference over the env step
        x_velocity = (data.qpos[0] - data0.qpos[0]) / self.dt
        ctrl = self.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1)
        task = self._task_reward(data0, data, x_velocity)
        reward = task - ctrl
        return state.replace(
            pipeline_state=data,
            obs=self._obs(data),
            reward=reward.astype(jnp.float32),
            done=jnp.float32(0.0),
            metrics={**state.metrics, **self._metrics(data, x_velocity, task, -ctrl)},
        )

    # --- task-specific pieces (overridden by the flip task) ---------------------------------
    def _task_reward(self, data0: mjx.Data, data: mjx.Data, x_velocity: jax.Array) -> jax.Array:
        del data0, data
        return self.forward_reward_weight * x_velocity

    def _metrics(
        self, data: mjx.Data, x_velocity: jax.Array, task: jax.Array, ctrl: jax.Array
    ) -> dict[str, jax.Array]:
        return {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "reward_forward": task,
            "reward_ctrl": ctrl,
        }

    def _obs(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos[1:], data.qvel])

    # --- observation-space functions --------------------------------------------------------
    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The HalfCheetah-v5 reward from observations, *approximate* in the forward term.

        The simulator's forward term is the finite difference `(x_after - x_before) / dt` (the
        mean x-velocity over the 5 Euler substeps), but x is not observed. It is approximated
        by the trapezoid of the root x-velocities at the start and end of the step,
        `(obs[8] + next_obs[8]) / 2`. On random-action transitions (tests/test_half_cheetah.py)
        this errs by 0.15 on average against 0.24 for the end-of-step velocity `next_obs[8]`
        alone (mean |x-velocity| 0.48 there): the velocity changes within the 0.05 s step. The
        control cost is exact.

        Args:
            obs: [..., 17].
            action: [..., 6].
            next_obs: [..., 17].

        Returns:
            reward [...], float32.
        """
        ctrl = self.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1)
        x_velocity = 0.5 * (obs[..., _OBS_XVEL] + next_obs[..., _OBS_XVEL])
        return self.forward_reward_weight * x_velocity - ctrl

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """HalfCheetah never terminates. Shapes: next_obs [..., 17] -> bool [...]."""
        del obs, action
        return jnp.zeros(next_obs.shape[:-1], dtype=bool)


def backflip_sign(mj_model: mujoco.MjModel) -> float:
    """+1 or -1 such that `sign * qvel[rooty]` is the angular velocity of a backflip.

    A backflip pitches the nose (+x) up (+z): the angular velocity w satisfies w x e_x = +e_z, so
    w points along -e_y, i.e. toward the default camera, which looks along +y; seen from the
    camera the body turns counter-clockwise. The rooty hinge contributes `qvel * axis` to the
    torso's angular velocity (the torso frame is aligned with the world frame, as the root
    joints are slides plus this hinge), so the sign is `axis . (-e_y)`.
    """
    jid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, "rooty")
    if jid < 0:
        raise ValueError("model has no 'rooty' joint")
    axis = np.asarray(mj_model.jnt_axis[jid], dtype=np.float64)
    sign = float(np.dot(axis, [0.0, -1.0, 0.0]))
    if abs(abs(sign) - 1.0) > 1e-6:
        raise ValueError(f"rooty axis {axis} is not along the y axis")
    return float(np.sign(sign))


class HalfCheetahFlip(HalfCheetah):
    """HalfCheetah backflip ("roll"/flip task): reward = backflip rotation rate - 0.1 |a|^2.

    The rotation term is `sign * (rooty_after - rooty_before) / dt`, the mean rooty angular
    velocity over the step's 5 substeps, with `sign = backflip_sign(model)` = -1 for
    Gymnasium's model (rooty axis +y, and a positive rooty rotation pitches the nose down): as
    Gymnasium's forward reward is the x displacement over dt, this is the angle turned over
    dt, so a return's rotation term sums to the episode's net rotation / dt. The end-of-step
    velocity `qvel[2]`, sampled once per step, is not: a policy that rocks in time with the
    control rate scores with it and turns nowhere (a 40k-step CPU run of MBPO scored 36-43
    that way with a net rotation of -0.16 to 0.12 rad; benchmarks/RESULTS.md, "The backflip
    HalfCheetah at CPU scale"). The same dynamics, observation, reset and (non-)termination as
    `HalfCheetah`.

    Args:
        physics: "faithful" or "fast" (see `envs.base`).
        frame_skip: physics steps per environment step.
        flip_reward_weight: weight of the backflip angular velocity.
        ctrl_cost_weight: weight of |a|^2.
        reset_noise_scale: half-width of the uniform qpos noise and std of the qvel noise.
    """

    def __init__(
        self,
        physics: str = "faithful",
        frame_skip: int = 5,
        flip_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
    ):
        super().__init__(
            physics=physics,
            frame_skip=frame_skip,
            ctrl_cost_weight=ctrl_cost_weight,
            reset_noise_scale=reset_noise_scale,
        )
        self.flip_reward_weight = float(flip_reward_weight)
        self.flip_sign = backflip_sign(self._mj_model)

    def _task_reward(self, data0: mjx.Data, data: mjx.Data, x_velocity: jax.Array) -> jax.Array:
        del x_velocity
        return self.flip_reward_weight * self.flip_sign * (data.qpos[2] - data0.qpos[2]) / self.dt

    def _metrics(
        self, data: mjx.Data, x_velocity: jax.Array, task: jax.Array, ctrl: jax.Array
    ) -> dict[str, jax.Array]:
        return {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "angular_velocity": self.flip_sign * data.qvel[2],
            "backflip_angle": self.flip_sign * data.qpos[2],
            "reward_flip": task,
            "reward_ctrl": ctrl,
        }

    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The backflip reward from observations; *exact* (the rooty angle before and after
        the step is `obs[1]` and `next_obs[1]` = `qpos[2]`).

        Args:
            obs: [..., 17].
            action: [..., 6].
            next_obs: [..., 17].

        Returns:
            reward [...], float32.
        """
        ctrl = self.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1)
        turned = next_obs[..., _OBS_ROOTY] - obs[..., _OBS_ROOTY]
        return self.flip_reward_weight * self.flip_sign * turned / self.dt - ctrl
