"""Side-by-side stepping of the MJX environments and Gymnasium's own MuJoCo ones.

Used by the parity tests (tests/test_env_parity.py) and the solver-fidelity benchmark
(benchmarks/solver_fidelity.py). Both sides start from the same (qpos, qvel), set through
Gymnasium's `set_state` (which runs `mj_forward`, like `MjxEnv._init_data`), and take the same
actions.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

import envs

GYM_ID = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5"}


class GymnasiumPair:
    """An MJX env, its jitted batched functions and the matching Gymnasium env (compiled once).

    Args:
        name: "hopper" or "halfcheetah" (the environments with a Gymnasium counterpart).
        physics: the MJX env's physics mode, if `env` is not given.
        env: an already built MJX env of that name (e.g. one with `set_solver` applied).
        step_compiler_options: XLA options for compiling the jitted step (`jax.jit`'s
            `compiler_options`), e.g. the optimisation level of a test suite's many-step runs.
    """

    def __init__(
        self,
        name: str,
        physics: str = "faithful",
        env: Any = None,
        step_compiler_options: dict[str, Any] | None = None,
    ):
        if name not in GYM_ID:
            raise ValueError(f"no Gymnasium counterpart for {name!r}; valid: {sorted(GYM_ID)}")
        self.name = name
        self.env = env if env is not None else envs.make(name, physics=physics)
        self.reset_to = jax.jit(jax.vmap(self.env.reset_to))
        self.step = jax.jit(jax.vmap(self.env.step), compiler_options=step_compiler_options)
        self.gym = gym.make(GYM_ID[name]).unwrapped
        self.gym.reset(seed=0)

    def random_states(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """States around the initial pose, low enough that most touch the floor."""
        m = self.gym.model
        if self.name == "hopper":
            qpos = self.gym.init_qpos + rng.uniform(-0.1, 0.1, (n, m.nq))
            qpos[:, 1] = rng.uniform(0.9, 1.3, n)  # torso height: foot in / above the floor
            qvel = rng.uniform(-1.0, 1.0, (n, m.nv))
        else:
            qpos = self.gym.init_qpos + rng.uniform(-0.3, 0.3, (n, m.nq))
            qpos[:, 1] = rng.uniform(-0.2, 0.1, n)  # rootz offset: legs pressed into the floor
            qvel = rng.normal(0.0, 1.0, (n, m.nv))
        return qpos, qvel

    def trajectory_states(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Start states for multi-step comparisons: as `random_states`, but Hopper starts
        healthy (near the reset pose) so the trajectory is a real hopping episode."""
        qpos, qvel = self.random_states(rng, n)
        if self.name == "hopper":
            qpos[:, 1] = self.gym.init_qpos[1] + rng.uniform(-0.02, 0.0, n)
            qpos[:, 2] = rng.uniform(-0.05, 0.05, n)
        return qpos, qvel

    def gym_rollout(self, qpos, qvel, actions):
        """Gymnasium trajectories. actions [T, n, A] -> obs [T, n, O], reward, terminated, ncon."""
        t, n = actions.shape[:2]
        obs = np.zeros((t, n, self.env.observation_size))
        rew = np.zeros((t, n))
        term = np.zeros((t, n), dtype=bool)
        ncon = np.zeros(n, dtype=int)
        for i in range(n):
            self.gym.set_state(qpos[i], qvel[i])
            # MJX starts from a zero warm start; so does this (the solver converges regardless)
            self.gym.data.qacc_warmstart[:] = 0.0
            ncon[i] = self.gym.data.ncon
            for k in range(t):
                obs[k, i], rew[k, i], term[k, i], _, _ = self.gym.step(actions[k, i])
        return obs, rew, term, ncon

    def mjx_rollout(self, qpos, qvel, actions, batch: int | None = None):
        """MJX trajectories. actions [T, n, A] -> obs [T, n, O], reward [T, n], terminated.

        Args:
            qpos, qvel: [n, nq], [n, nv] start states.
            actions: [T, n, A].
            batch: run the jitted step at this batch size (>= n; the first state and its
                actions fill the extra rows, whose results are dropped), so that calls with
                different n share one compiled step. Default: n.
        """
        n = qpos.shape[0]
        batch = n if batch is None else batch
        if batch < n:
            raise ValueError(f"batch {batch} is smaller than the {n} states")
        fill = np.r_[np.arange(n), np.zeros(batch - n, dtype=int)]
        qpos, qvel, actions = qpos[fill], qvel[fill], np.asarray(actions)[:, fill]
        state = self.reset_to(jnp.asarray(qpos), jnp.asarray(qvel))
        obs, rew, term = [], [], []
        for a in actions:
            state = self.step(state, jnp.asarray(a, dtype=jnp.float32))
            obs.append(np.asarray(state.obs)[:n])
            rew.append(np.asarray(state.reward)[:n])
            term.append(np.asarray(state.done)[:n] > 0)
        return np.stack(obs), np.stack(rew), np.stack(term)
