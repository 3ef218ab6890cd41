"""Shared machinery of the MJX environments: physics options, stepping, training wrappers.

Every environment subclasses `MjxEnv`, which implements Brax's `brax.envs.base.Env` interface on
top of `mujoco.mjx`, so it works under `jax.jit`, `jax.vmap` and `lax.scan` and is accepted by
Brax's wrappers and `brax.training` agents unchanged.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from mujoco import mjx

from envs import solver_loop


class Physics(NamedTuple):
    """A parsed physics mode (`parse_physics`).

    Attributes:
        newton: Newton iteration cap, or None to keep the model's own options (faithful).
        line_search: line-search iteration cap, or None (faithful).
        loop: how the Newton iterations run: "while" (MJX's `while_loop`, the default) or
            "fixed" (a static-length scan with the same result, `envs.solver_loop`).
    """

    newton: int | None
    line_search: int | None
    loop: str


def parse_physics(physics: str) -> Physics:
    """Validates a physics mode and returns its solver caps and Newton loop.

    Modes: "faithful", "fast" (4:8), or "solver I:L" (I Newton iterations, L line-search
    iterations, both >= 1) for settings measured against these two (benchmarks/RESULTS.md),
    each optionally followed by the Newton loop, "while" (the default) or "fixed". The loop
    never changes the result; "fixed" was slower on the H100 and the CPU (`envs.solver_loop`).

    Raises:
        ValueError: anything else, naming the valid forms.
    """
    words = str(physics).split()
    loop = None
    if len(words) > 1 and words[-1] in solver_loop.LOOPS:
        loop = words.pop()
    if words == ["faithful"]:
        return Physics(None, None, loop or "while")
    if words == ["fast"]:
        return Physics(4, 8, loop or "while")
    if len(words) == 2 and words[0] == "solver":
        newton, _, line = words[1].partition(":")
        if newton.isdigit() and line.isdigit() and min(int(newton), int(line)) > 0:
            return Physics(int(newton), int(line), loop or "while")
    raise ValueError(
        f"unknown physics {physics!r}; valid: faithful, fast, or 'solver I:L' with I, L >= 1, "
        f"each optionally followed by a Newton loop ({', '.join(solver_loop.LOOPS)})"
    )


def solver_caps(physics: str) -> tuple[int, int] | None:
    """The (Newton, line-search) caps of a physics mode, or None for faithful.

    Raises:
        ValueError: an unknown mode (`parse_physics`).
    """
    p = parse_physics(physics)
    return None if p.newton is None else (p.newton, p.line_search)


def gymnasium_asset(filename: str) -> str:
    """Path of a MuJoCo model shipped by the installed `gymnasium` package.

    The XML is read from Gymnasium's own assets so that the models stay identical to the
    reference environments (and are not copied into this repository).
    """
    try:
        import gymnasium
    except ImportError as e:  # pragma: no cover - gymnasium is a dependency
        raise ImportError("the MuJoCo environments need `gymnasium[mujoco]` installed") from e
    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", filename)
    if not os.path.exists(path):
        raise FileNotFoundError(f"gymnasium asset {filename!r} not found at {path}")
    return path


def apply_physics(mj_model: mujoco.MjModel, physics: str) -> mujoco.MjModel:
    """Sets the solver options of a physics mode on `mj_model` (in place) and returns it.

    `faithful` keeps the model's own options (Gymnasium's: Newton solver, 100 iterations, 50
    line-search iterations, tolerance 1e-8; RK4 for Hopper, Euler for HalfCheetah), so the
    dynamics match Gymnasium up to float32 (tests/test_env_parity.py).

    `fast` caps the Newton solver at 4 iterations with 8 line-search steps and keeps the
    model's integrator. Under `vmap` the solver's while-loop runs until the slowest environment
    of the batch converges, and in float32 the 1e-8 tolerance is often never met, so the cap is
    where the time goes; on these models 4 iterations already reach the converged contact
    forces. Measured one step against Gymnasium from 24 floor-contact states (CPU shared with
    other jobs, batch 24; max abs obs error / env steps per second):

        Hopper       faithful 2.8e-5 / 237   4+8 (chosen) 2.8e-5 / 652
                     1+4 0.40 / 1556         4+8 Euler 0.29 / 1777    1+4 Euler 2.7 / 8008
        HalfCheetah  faithful 5.5e-5 / 147   4+8 (chosen) 5.5e-5 / 1279   1+4 32 / 3011

    One iteration leaves the contact forces far from converged, and Euler instead of RK4 for
    Hopper changes the dynamics by ~0.3 in a step; both were rejected.

    "solver I:L" caps the solver at I Newton and L line-search iterations (never above the
    model's own); e.g. "solver 4:1" has fast's fidelity on both models and steps 1.23x faster
    than fast on the H100 at batch 4 (benchmarks/RESULTS.md).
    """
    caps = solver_caps(physics)
    if caps is not None:
        mj_model.opt.iterations = min(int(mj_model.opt.iterations), caps[0])
        mj_model.opt.ls_iterations = min(int(mj_model.opt.ls_iterations), caps[1])
    return mj_model


class MjxEnv(Env):
    """Base class: an MJX model stepped `frame_skip` times per environment step.

    Subclasses implement `reset`, `step`, `reward_fn` and `termination_fn`; they use
    `_init_data` to build a physics state from (qpos, qvel) and `_physics_step` to advance it.
    """

    def __init__(self, mj_model: mujoco.MjModel, frame_skip: int, physics: str = "faithful"):
        self._mj_model = apply_physics(mj_model, physics)
        self._mjx_model = mjx.put_model(self._mj_model)
        self._frame_skip = int(frame_skip)
        self.physics = physics

    # --- Brax Env interface -------------------------------------------------------------
    def set_solver(self, iterations: int, ls_iterations: int, loop: str = "while") -> MjxEnv:
        """Caps the Newton solver at `iterations` / `ls_iterations` (in place; returns self).

        For probing settings cheaper than `fast`; their fidelity is not checked here (compare
        against Gymnasium as tests/test_env_parity.py does). `physics` becomes "solver I:L"
        followed by `loop` unless it is the default ("while", `parse_physics`).
        """
        if iterations < 1 or ls_iterations < 1:
            raise ValueError(f"solver caps must be >= 1, got {iterations}:{ls_iterations}")
        if loop not in solver_loop.LOOPS:
            raise ValueError(f"unknown Newton loop {loop!r}; valid: {', '.join(solver_loop.LOOPS)}")
        self._mj_model.opt.iterations = int(iterations)
        self._mj_model.opt.ls_iterations = int(ls_iterations)
        self._mjx_model = mjx.put_model(self._mj_model)
        suffix = "" if loop == "while" else f" {loop}"
        self.physics = f"solver {iterations}:{ls_iterations}{suffix}"
        return self

    @property
    def newton_loop(self) -> str:
        """How the Newton iterations run: "while" or "fixed" (`parse_physics`)."""
        return parse_physics(self.physics).loop

    @property
    def observation_size(self) -> int:
        obs = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return int(obs.shape[-1])

    @property
    def action_size(self) -> int:
        return int(self._mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    # --- physics --------------------------------------------------------------------------
    @property
    def mj_model(self) -> mujoco.MjModel:
        return self._mj_model

    @property
    def mjx_model(self) -> mjx.Model:
        return self._mjx_model

    @property
    def sys(self) -> mjx.Model:
        """The MJX model, under the name Brax's code uses."""
        return self._mjx_model

    @property
    def dt(self) -> float:
        """Seconds per environment step."""
        return float(self._mj_model.opt.timestep) * self._frame_skip

    @property
    def frame_skip(self) -> int:
        return self._frame_skip

    def _init_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Physics state with the given generalised positions and velocities."""
        data = mjx.make_data(self._mjx_model)
        data = data.replace(qpos=qpos, qvel=qvel)
        with self._solver_context():
            return mjx.forward(self._mjx_model, data)

    def _physics_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """Advances `frame_skip` physics steps holding the control fixed."""
        data = data.replace(ctrl=ctrl)

        def body(d, _):
            return mjx.step(self._mjx_model, d), None

        with self._solver_context():
            data, _ = jax.lax.scan(body, data, None, length=self._frame_skip)
        return data

    def _solver_context(self) -> contextlib.AbstractContextManager:
        """The Newton loop of this env's physics mode, for the MJX calls traced inside it."""
        if self.newton_loop == "fixed":
            return solver_loop.fixed_newton_loop(int(self._mj_model.opt.iterations))
        return contextlib.nullcontext()

    # --- observation-space functions for models and planners --------------------------------
    def reward_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        raise NotImplementedError

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        raise NotImplementedError


class ResampleAutoReset(Wrapper):
    """Auto-reset that draws a fresh random initial state for every new episode.

    Brax's `AutoResetWrapper` restores one fixed initial state per environment; MBPO and SAC need
    i.i.d. initial states. Expects a batched (vmapped, episode-wrapped) environment. The key for
    each reset is carried in `state.info["reset_rng"]`.

    After `step`, for environments whose episode ended: `state.obs` and the physics state are those
    of the new episode, `state.done` is 1, `state.reward` is the reward of the final step,
    `state.info["truncation"]` tells a time limit from a termination, and
    `state.info["final_obs"]` holds the observation the final step actually reached.
    """

    # info entries that describe the step just taken, so they survive the reset
    _KEEP = frozenset({"truncation", "episode_done", "episode_metrics", "reset_rng"})

    def reset(self, rng: jax.Array) -> State:
        if rng.ndim != 2:
            raise ValueError("ResampleAutoReset expects a batch of keys [num_envs, 2]")
        keys = jax.vmap(lambda k: jax.random.split(k, 2))(rng)
        state = self.env.reset(keys[:, 0])
        state.info["reset_rng"] = keys[:, 1]
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        keys = jax.vmap(lambda k: jax.random.split(k, 2))(state.info["reset_rng"])
        done = state.done.astype(bool)

        def where_done(new: Any, old: Any) -> Any:
            d = jnp.reshape(done, done.shape + (1,) * (jnp.ndim(old) - done.ndim))
            return jnp.where(d, new, old).astype(jnp.result_type(old))

        def replace_done(operand: tuple[Any, jax.Array, dict]) -> tuple[Any, jax.Array, dict]:
            pipeline_state, obs, info = operand
            fresh = self.env.reset(keys[:, 0])
            info = dict(info)
            for name, value in fresh.info.items():
                if name not in self._KEEP and name in info:
                    info[name] = jax.tree.map(where_done, value, info[name])
            return (
                jax.tree.map(where_done, fresh.pipeline_state, pipeline_state),
                where_done(fresh.obs, obs),
                info,
            )

        # A reset costs an `mjx.forward` per environment; skip it on the (most) steps where no
        # episode of the batch ended. This wrapper sits outside the vmap, so the cond on the
        # whole batch stays a real branch instead of becoming a select.
        operand = (state.pipeline_state, state.obs, dict(state.info))
        pipeline_state, obs, info = jax.lax.cond(
            jnp.any(done), replace_done, lambda op: op, operand
        )
        info["final_obs"] = state.obs
        info["reset_rng"] = keys[:, 1]
        return state.replace(pipeline_state=pipeline_state, obs=obs, info=info)


def wrap_for_training(env: Env, episode_length: int = 1000) -> Env:
    """Batched training wrapper: time limit, vmap, and resampling auto-reset.

    Args:
        env: an unbatched environment from `envs.make`.
        episode_length: steps before truncation.

    Returns:
        An environment whose `reset` takes keys [num_envs, 2] and whose `step` takes actions
        [num_envs, action_size]; see `ResampleAutoReset` for the episode-end conventions.
    """
    if episode_length <= 0:
        raise ValueError(f"episode_length must be positive, got {episode_length}")
    return ResampleAutoReset(VmapWrapper(EpisodeWrapper(env, episode_length, action_repeat=1)))
