"""A pure-JAX point-mass task with a known optimal policy, for tests and quick checks.

Not an MJX model: it exists so that learning tests (SAC, MBPO, planners) run in seconds on a CPU
and can be compared against an exact optimum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class PointMass(Env):
    """A point in R^dim moved by `step_size * action`; the reward is -||x_{t+1}||_1.

    Reset draws x ~ U(-1, 1)^dim. The optimal policy moves straight to the origin at full speed,
    `a* = -clip(x / step_size, -1, 1)`, so its return is computable exactly (`optimal_action`).
    Episodes never terminate; a time limit comes from `wrap_for_training`.

    Args:
        dim: dimension of the position (= observation size = action size).
        step_size: displacement per unit action.
        physics: accepted for interface parity with the MJX environments; ignored.
    """

    def __init__(self, dim: int = 1, step_size: float = 0.1, physics: str = "faithful"):
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        self.dim = int(dim)
        self.step_size = float(step_size)
        self.physics = physics

    @property
    def observation_size(self) -> int:
        return self.dim

    @property
    def action_size(self) -> int:
        return self.dim

    @property
    def backend(self) -> str:
        return "jax"

    @property
    def dt(self) -> float:
        return self.step_size

    def reset(self, rng: jax.Array) -> State:
        x = jax.random.uniform(rng, (self.dim,), minval=-1.0, maxval=1.0)
        return State(pipeline_state=None, obs=x, reward=jnp.float32(0), done=jnp.float32(0))

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        x = state.obs + self.step_size * action
        reward = self.reward_fn(state.obs, action, x)
        return state.replace(obs=x, reward=reward, done=jnp.zeros_like(reward))

    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """-||next_obs||_1, exact. Shapes: [..., dim] -> [...]."""
        return -jnp.sum(jnp.abs(next_obs), axis=-1)

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Never terminates. Shapes: [..., dim] -> bool [...]."""
        return jnp.zeros(next_obs.shape[:-1], dtype=bool)

    def optimal_action(self, obs: jax.Array) -> jax.Array:
        """The optimal action, [..., dim] -> [..., dim]."""
        return -jnp.clip(obs / self.step_size, -1.0, 1.0)
