"""The one-hole one-ball (OHOB) patience cube on MJX (paper 004, section 3.1).

A ball rolls on a 1.5 in x 1.5 in plate inside a small closed cube; the plate is tilted about its
x and y axes by two torque motors, and the task is to bring the ball into the hole at the plate's
centre. Model: `envs/assets/ohob_cube.xml`, written for this project.

State, action, reward (the paper's, with the units the paper leaves open fixed here):

    s = [x, xdot, theta_y, theta_y_dot, y, ydot, theta_x, theta_x_dot]      (observation, 8)
    a = [tau_y, tau_x] in [-1, 1]^2, torque = 1 mN m * a                       (action, 2)
    r(s_t, a_t, s_{t+1}) = -(a_t^T R a_t + s_t^T Q s_t) + r_K * captured(s_{t+1})
    R = diag(0.0201, 0.0201),  Q = diag(c_p, c_v, c_theta, c_omega, c_p, c_v, c_theta, c_omega),
    c_p = 1.04, c_v = 1e-4, c_theta = 1.2538, c_omega = 4e-4.

(x, y) is the ball centre relative to the hole in the plate frame, in inches, and (xdot, ydot)
its velocity in that frame, in in/s (the paper gives the workspace in inches); angles are in rad,
rates in rad/s. The quadratic cost uses s_t, the state *before* the step, with the action applied
in it, as the paper's LQR-style r(s_k, a_k); the final reward r_K is paid on the step whose
resulting state s_{t+1} is captured, and that step terminates the episode. The action in the cost
is the clipped one. `reward_fn` and `termination_fn` compute exactly this from observations.

Conventions (right-handed rotations): theta_x rotates the plate about x (the outer gimbal axis),
theta_y about the gimbal ring's y axis. +theta_y lowers the +x edge, so it accelerates the ball
toward +x; +theta_x raises the +y edge, so it accelerates the ball toward -y.

Capture: the ball is captured when its centre is over the hole, x^2 + y^2 < hole_radius^2, in
the state reached at the end of an environment step. A ball whose centre is inside the rim has
lost its support (it rests on one rim point beside its centre) and drops in. There is no speed
condition: checking only at step ends (every 20 ms) already lets a fast ball skip the hole, as a
real one does when it crosses the 4.8 mm hole quicker than it can sink. The fall itself is not
simulated; the episode simply ends, so capture depends on (x, y) of s_{t+1} alone and
`termination_fn` is exact.

Physical parameters (SI in the model, chosen so the dynamics are those of a real desk toy on a
small gimbal, and so MJX needs no collision detection):

- Plate: 1.5 in (38.1 mm) square inside the walls; hole radius 3/32 in (2.38 mm, diameter
  1.5 ball diameters, the usual patience-puzzle clearance).
- Ball: 1/8 in steel ball, radius 1/16 in (1.5875 mm), 7850 kg/m^3 -> 0.1316 g.
- The ball moves on two slide joints along the plate axes, a constrained ball-on-plate model: the
  closed cube's lid is a ball diameter above the plate, so the ball cannot leave its plane. The
  walls are the slides' limits at +-(0.75 in - ball radius) = +-0.6875 in, exact for a ball in a
  square box (it touches the x walls iff |x| = 0.6875 in). The limits' solref time constant is
  4 ms (2 timesteps, the stiffest the integrator resolves), critically damped: a 0.4 m/s impact
  penetrates 0.7 mm and rebounds at 0.2 of its speed (steel on acrylic: a dull, short bounce).
- Rolling without slipping: armature 2/5 m on each slide adds the ball's rotational inertia,
  giving the rolling-ball acceleration 5/7 g sin(tilt). Viscous damping 3.6e-5 N s/m models
  rolling resistance (a ball on a level plate slows with a 5 s time constant).
- Tilting body: the cube, a 3 mm acrylic shell 44 mm across (40 g, I = 5/18 m s^2 = 2.2e-5 kg m^2),
  centred on the pivots so its weight exerts no torque; the outer axis also carries a 10 g ring.
- Hinges: range +-0.5 rad (the gimbal's stops); stiffness 3.3e-3 N m/rad (centring springs) and
  damping 3.9e-4 N m s/rad give a natural frequency of ~12 rad/s (2 Hz), damping ratio ~0.7. The
  springs make a held action a held tilt, so the plant is stable and a constant bias does not
  drive the plate into its stops. (The ball's own weight, 1.3 mN at most 17 mm off-axis, tilts
  the sprung plate by at most 0.007 rad toward it: a weak, physical drift the agent corrects.)
- Motors: gear 1 mN m, so full action holds a tilt of 1e-3 / 3.3e-3 = 0.30 rad (17 deg), where
  the ball accelerates at 2.1 m/s^2 and crosses the plate in ~0.2 s.
- Timestep 2 ms (Euler, damping implicit), frame skip 10: dt = 20 ms (50 Hz control), many
  steps per plate period (0.5 s) and per wall impact (~10 ms). No geom collides (contype =
  conaffinity = 0, geoms are only for rendering and the hole is decided geometrically), so MJX
  runs no collision detection; the only constraints are joint limits.

Reset: ball at rest, uniform over the workspace [-0.6875, 0.6875]^2 in outside the hole
(rejection sampling); plate near level, angles and rates uniform in +-`reset_angle` rad and
+-`reset_rate` rad/s. Time limit: `OHOBCube.episode_length` = 500 steps (10 s) via
`envs.wrap_for_training(env, OHOBCube.episode_length)`; the environment itself never truncates.
"""

from __future__ import annotations

import os
from typing import ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from envs.base import MjxEnv

ASSET = os.path.join(os.path.dirname(__file__), "assets", "ohob_cube.xml")
INCH = 0.0254  # metres per inch

# obs layout, the paper's order
OBS_X, OBS_XDOT, OBS_THY, OBS_THY_DOT, OBS_Y, OBS_YDOT, OBS_THX, OBS_THX_DOT = range(8)

C_A = 0.0201
C_P, C_V, C_THETA, C_OMEGA = 1.04, 1e-4, 1.2538, 4e-4
R_DIAG = (C_A, C_A)
Q_DIAG = (C_P, C_V, C_THETA, C_OMEGA, C_P, C_V, C_THETA, C_OMEGA)


class OHOBCube(MjxEnv):
    """OHOB patience cube: tilt the plate to roll the ball into the central hole.

    See the module docstring for the state, reward, conventions and physical parameters.

    Args:
        final_reward: r_K, paid once on the step that captures the ball.
        hole_radius: capture radius in inches (3/32 in).
        reset_angle: half-width of the uniform initial plate angles, rad.
        reset_rate: half-width of the uniform initial plate rates, rad/s.
        frame_skip: physics steps (2 ms) per environment step.
        physics: "faithful" or "fast" (see `envs.base.apply_physics`).
    """

    episode_length: ClassVar[int] = 500  # 10 s at dt = 20 ms

    def __init__(
        self,
        final_reward: float = 100.0,
        hole_radius: float = 3.0 / 32.0,
        reset_angle: float = 0.05,
        reset_rate: float = 0.05,
        frame_skip: int = 10,
        physics: str = "faithful",
    ):
        if hole_radius <= 0:
            raise ValueError(f"hole_radius must be positive, got {hole_radius}")
        mj_model = mujoco.MjModel.from_xml_path(ASSET)
        super().__init__(mj_model, frame_skip=frame_skip, physics=physics)
        self.final_reward = float(final_reward)
        self.hole_radius = float(hole_radius)
        self.reset_angle = float(reset_angle)
        self.reset_rate = float(reset_rate)
        adr = {n: int(mj_model.joint(n).qposadr[0]) for n in ("theta_x", "theta_y", "ball_x")}
        # no free joints, so qpos and qvel addresses coincide
        self._ithx, self._ithy, self._ix = adr["theta_x"], adr["theta_y"], adr["ball_x"]
        self._iy = int(mj_model.joint("ball_y").qposadr[0])
        # workspace half-width for the ball centre, inches (the slides' limits)
        self.half_width = float(mj_model.joint("ball_x").range[1]) / INCH
        if self.hole_radius >= self.half_width:
            raise ValueError(f"hole_radius {hole_radius} does not fit the workspace")
        # obs rows of the four positions (the rates follow each) and their qpos/qvel indices
        self._rows = np.array([OBS_X, OBS_THY, OBS_Y, OBS_THX])
        self._qidx = np.array([self._ix, self._ithy, self._iy, self._ithx])
        self._to_obs = np.array([1 / INCH, 1.0, 1 / INCH, 1.0], np.float32)  # m -> in

    # --- Brax Env interface -------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        """Random initial state (see module docstring). rng: key [2]; obs [8]."""
        return self.state_from_obs(self.sample_initial_obs(rng))

    def sample_initial_obs(self, rng: jax.Array) -> jax.Array:
        """An initial observation [8] drawn from the reset distribution (no physics)."""
        k_ball, k_ang, k_rate = jax.random.split(rng, 3)
        w, r2 = self.half_width, self.hole_radius**2

        # exact uniform sampling outside the hole; accepts in 1-2 draws (hole is 1.5% of area)
        def draw(carry):
            key, _ = carry
            key, sub = jax.random.split(key)
            return key, jax.random.uniform(sub, (2,), minval=-w, maxval=w)

        def inside(carry):
            return jnp.sum(jnp.square(carry[1])) < r2

        _, xy = jax.lax.while_loop(inside, draw, draw((k_ball, jnp.zeros(2))))
        ang = jax.random.uniform(k_ang, (2,), minval=-self.reset_angle, maxval=self.reset_angle)
        rate = jax.random.uniform(k_rate, (2,), minval=-self.reset_rate, maxval=self.reset_rate)
        obs = jnp.zeros(8).at[jnp.array([OBS_X, OBS_Y])].set(xy)
        obs = obs.at[jnp.array([OBS_THY, OBS_THX])].set(ang)
        return obs.at[jnp.array([OBS_THY_DOT, OBS_THX_DOT])].set(rate)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array) -> State:
        """State with the given qpos [4] and qvel [4] (SI; order theta_x, theta_y, x, y)."""
        data = self._init_data(qpos.astype(jnp.float32), qvel.astype(jnp.float32))
        obs = self._obs(data)
        zero = jnp.float32(0.0)
        metrics = {"distance": jnp.linalg.norm(obs[jnp.array([OBS_X, OBS_Y])]), "captured": zero}
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics=metrics)

    def state_from_obs(self, obs: jax.Array) -> State:
        """The physics state whose observation is `obs` [8] (the obs is the full state)."""
        qpos, qvel = self.obs_to_q(obs)
        return self.reset_to(qpos, qvel)

    def step(self, state: State, action: jax.Array) -> State:
        """One environment step (frame_skip physics steps). action [2] -> obs [8]."""
        action = jnp.clip(action, -1.0, 1.0)
        data = self._physics_step(state.pipeline_state, action)
        obs = self._obs(data)
        reward = self.reward_fn(state.obs, action, obs)
        done = self.termination_fn(state.obs, action, obs).astype(jnp.float32)
        metrics = {"distance": jnp.linalg.norm(obs[jnp.array([OBS_X, OBS_Y])]), "captured": done}
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=reward.astype(jnp.float32),
            done=done,
            metrics={**state.metrics, **metrics},
        )

    # --- obs <-> physics --------------------------------------------------------------------
    def _obs(self, data: mjx.Data) -> jax.Array:
        # slide joints live in the plate's frame, so qpos/qvel of the ball are already the
        # position relative to the hole and the velocity in the plate frame
        return self.q_to_obs(data.qpos, data.qvel)

    def q_to_obs(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """Observation [..., 8] from qpos [..., 4], qvel [..., 4] (SI)."""
        obs = jnp.zeros((*qpos.shape[:-1], 8), jnp.float32)
        obs = obs.at[..., self._rows].set(qpos[..., self._qidx] * self._to_obs)
        return obs.at[..., self._rows + 1].set(qvel[..., self._qidx] * self._to_obs)

    def obs_to_q(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(qpos [..., 4], qvel [..., 4]) in SI from an observation [..., 8]."""
        q = jnp.zeros((*obs.shape[:-1], 4), jnp.float32)
        qpos = q.at[..., self._qidx].set(obs[..., self._rows] / self._to_obs)
        qvel = q.at[..., self._qidx].set(obs[..., self._rows + 1] / self._to_obs)
        return qpos, qvel

    # --- observation-space functions --------------------------------------------------------
    def captured(self, obs: jax.Array) -> jax.Array:
        """Whether the ball centre is over the hole. obs [..., 8] -> bool [...]."""
        return jnp.square(obs[..., OBS_X]) + jnp.square(obs[..., OBS_Y]) < self.hole_radius**2

    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The paper's reward, exact: -(a^T R a + s^T Q s) + r_K [next_obs captured].

        Args:
            obs: s_t [..., 8], the state the action is applied in.
            action: a_t [..., 2] (clipped to [-1, 1], as the environment does).
            next_obs: s_{t+1} [..., 8], used only for the capture bonus.

        Returns:
            reward [...], float32.
        """
        action = jnp.clip(action, -1.0, 1.0)
        cost = jnp.sum(jnp.asarray(R_DIAG) * jnp.square(action), axis=-1)
        cost = cost + jnp.sum(jnp.asarray(Q_DIAG) * jnp.square(obs), axis=-1)
        bonus = self.final_reward * self.captured(next_obs).astype(jnp.float32)
        return (bonus - cost).astype(jnp.float32)

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Terminated iff the ball is captured in `next_obs`, exact.

        Args:
            obs: [..., 8] (unused).
            action: [..., 2] (unused).
            next_obs: [..., 8].

        Returns:
            bool [...].
        """
        del obs, action
        return self.captured(next_obs)
