"""Hopper on MJX, faithful to Gymnasium's `Hopper-v5`.

Model: Gymnasium's own `hopper.xml` (RK4, timestep 0.002 s), frame skip 4, so dt = 0.008 s.
Observation (11,): `qpos[1:]` (z, torso angle, 3 joint angles) and `clip(qvel, -10, 10)` (6).
Reward: forward velocity `(x_after - x_before) / dt` + 1.0 while healthy - 1e-3 |a|^2.
Termination: unhealthy, i.e. not (all of `state_vector()[2:]` in (-100, 100), z in (0.7, inf),
torso angle in (-0.2, 0.2)), with strict inequalities as in Gymnasium.
Reset: `qpos0 + U(-5e-3, 5e-3)`, `U(-5e-3, 5e-3)` on qvel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import State
from mujoco import mjx

from envs.base import MjxEnv, gymnasium_asset

# obs layout: qpos[1:] occupies 0..4, clipped qvel 5..10
_OBS_Z, _OBS_ANGLE, _OBS_XVEL = 0, 1, 5
_VEL_CLIP = 10.0


class Hopper(MjxEnv):
    """Gymnasium Hopper-v5 on MJX. Keyword arguments and defaults are Gymnasium's.

    Args:
        physics: "faithful" (Gymnasium's solver settings) or "fast" (see `envs.base`).
        frame_skip: physics steps per environment step.
        forward_reward_weight: weight of the forward velocity.
        ctrl_cost_weight: weight of |a|^2.
        healthy_reward: reward per step while healthy.
        terminate_when_unhealthy: end the episode when unhealthy.
        healthy_state_range: open interval for `concat(qpos, qvel)[2:]`.
        healthy_z_range: open interval for the torso height qpos[1].
        healthy_angle_range: open interval for the torso angle qpos[2].
        reset_noise_scale: half-width of the uniform reset noise on qpos and qvel.
    """

    def __init__(
        self,
        physics: str = "faithful",
        frame_skip: int = 4,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-3,
        healthy_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        healthy_state_range: tuple[float, float] = (-100.0, 100.0),
        healthy_z_range: tuple[float, float] = (0.7, float("inf")),
        healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
        reset_noise_scale: float = 5e-3,
    ):
        mj_model = mujoco.MjModel.from_xml_path(gymnasium_asset("hopper.xml"))
        super().__init__(mj_model, frame_skip=frame_skip, physics=physics)
        self.forward_reward_weight = float(forward_reward_weight)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.healthy_reward = float(healthy_reward)
        self.terminate_when_unhealthy = bool(terminate_when_unhealthy)
        self.healthy_state_range = tuple(map(float, healthy_state_range))
        self.healthy_z_range = tuple(map(float, healthy_z_range))
        self.healthy_angle_range = tuple(map(float, healthy_angle_range))
        self.reset_noise_scale = float(reset_noise_scale)
        # Gymnasium's init_qpos is the model's qpos0 (rootz has ref=1.25, so qpos0[1] = 1.25)
        self._init_qpos = jnp.asarray(mj_model.qpos0, dtype=jnp.float32)

    # --- Brax Env interface -------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """Random initial state. rng: key [2]; obs [11]."""
        k_pos, k_vel = jax.random.split(rng)
        s = self.reset_noise_scale
        qpos = self._init_qpos + jax.random.uniform(
            k_pos, (self._mj_model.nq,), minval=-s, maxval=s
        )
        qvel = jax.random.uniform(k_vel, (self._mj_model.nv,), minval=-s, maxval=s)
        return self.reset_to(qpos, qvel)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array) -> State:
        """State with the given qpos [6] and qvel [6] (as Gymnasium's `set_state`)."""
        data = self._init_data(qpos.astype(jnp.float32), qvel.astype(jnp.float32))
        zero = jnp.float32(0.0)
        metrics = {
            "x_position": data.qpos[0],
            "x_velocity": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_survive": zero,
        }
        return State(
            pipeline_state=data,
            obs=self._obs(data),
            reward=zero,
            done=zero,
            metrics=metrics,
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One environment step (frame_skip physics steps). action [3] -> obs [11]."""
        data0 = state.pipeline_state
        data = self._physics_step(data0, action)
        # Gymnasium's forward velocity is the finite difference over the env step
        x_velocity = (data.qpos[0] - data0.qpos[0]) / self.dt
        healthy = self._is_healthy(data)
        forward = self.forward_reward_weight * x_velocity
        survive = self.healthy_reward * healthy.astype(jnp.float32)
        ctrl = self.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1)
        reward = forward + survive - ctrl
        done = jnp.logical_and(jnp.logical_not(healthy), self.terminate_when_unhealthy)
        metrics = {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
            "reward_survive": survive,
        }
        return state.replace(
            pipeline_state=data,
            obs=self._obs(data),
            reward=reward.astype(jnp.float32),
            done=done.astype(jnp.float32),
            metrics={**state.metrics, **metrics},
        )

    # --- helpers ----------------------------------------------------------------------------
    def _obs(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos[1:], jnp.clip(data.qvel, -_VEL_CLIP, _VEL_CLIP)])

    def _is_healthy(self, data: mjx.Data) -> jax.Array:
        # Gymnasium checks the *unclipped* state vector concat(qpos, qvel)[2:]
        state = jnp.concatenate([data.qpos, data.qvel])[2:]
        lo, hi = self.healthy_state_range
        zlo, zhi = self.healthy_z_range
        alo, ahi = self.healthy_angle_range
        z, angle = data.qpos[1], data.qpos[2]
        return (
            jnp.all((lo < state) & (state < hi))
            & (zlo < z)
            & (z < zhi)
            & (alo < angle)
            & (angle < ahi)
        )

    # --- observation-space functions --------------------------------------------------------
    def _healthy_from_obs(self, next_obs: jax.Array) -> jax.Array:
        lo, hi = self.healthy_state_range
        zlo, zhi = self.healthy_z_range
        alo, ahi = self.healthy_angle_range
        z, angle = next_obs[..., _OBS_Z], next_obs[..., _OBS_ANGLE]
        rest = next_obs[..., 1:]
        return (
            jnp.all(jnp.isfinite(next_obs), axis=-1)
            & jnp.all((lo < rest) & (rest < hi), axis=-1)
            & (zlo < z)
            & (z < zhi)
            & (alo < angle)
            & (angle < ahi)
        )

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """MBPO's known Hopper termination function, in observation space.

        Terminated unless `next_obs` is finite, `|next_obs[1:]| < 100`, height `next_obs[0] > 0.7`
        and `|angle| = |next_obs[1]| < 0.2` (the configured healthy ranges; the defaults are
        MBPO's constants). Equals the simulator's termination except that the observation clips
        the velocities to +-10, so a true |qvel| > 100 (never seen in practice) is missed.

        Args:
            obs: [..., 11] (unused).
            action: [..., 3] (unused).
            next_obs: [..., 11].

        Returns:
            bool [...].
        """
        del obs, action
        healthy = self._healthy_from_obs(next_obs)
        if not self.terminate_when_unhealthy:
            return jnp.zeros(next_obs.shape[:-1], dtype=bool)
        return jnp.logical_not(healthy)

    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The Hopper-v5 reward from observations, *approximate* in the forward term.

        The simulator's forward term is the finite difference `(x_after - x_before) / dt`, but x
        is not observed. It is approximated by the root x-velocity at the end of the step,
        `next_obs[5] = clip(qvel[0], -10, 10)`; the error (mean vs end-of-step velocity, and the
        clip) is measured in tests/test_hopper.py. The healthy bonus and control cost are exact
        up to the velocity clip in the healthy check (see `termination_fn`).

        Args:
            obs: [..., 11] (unused).
            action: [..., 3].
            next_obs: [..., 11].

        Returns:
            reward [...], float32.
        """
        del obs
        forward = self.forward_reward_weight * next_obs[..., _OBS_XVEL]
        survive = self.healthy_reward * self._healthy_from_obs(next_obs).astype(jnp.float32)
        ctrl = self.ctrl_cost_weight * jnp.sum(jnp.square(action), axis=-1)
        return forward + survive - ctrl
