"""Parity of the MJX environments with Gymnasium's own Hopper-v5 and HalfCheetah-v5.

Both sides start from the same (qpos, qvel) and take the same actions (`envs.parity`).

Tolerances. MJX runs in float32 (relative precision 1.2e-7) against MuJoCo's float64. The
observations are O(1)-O(10) (velocities up to ~20 in contact) and the Newton solver stops on a
float32 cost improvement, so one step carries errors of order 1e-6 to 1e-5, a relative 3e-6 of
the largest entries in the worst case (largest seen on this CPU: 6.2e-6 Hopper, 6.1e-5
HalfCheetah, printed by the test). `ONE_STEP_ATOL = 2e-4` leaves a 3x margin over the worst
case while still catching any modelling difference (a wrong frame skip, integrator, solver
option or observation term moves the state by >= 1e-2: Euler instead of Hopper's RK4 by ~0.3,
two Newton iterations instead of four by ~2e-2; `fast` stays at the faithful error).
Rewards are differences of positions over dt (0.008 s / 0.05 s), which amplifies the position
error by 1/dt; they get the same absolute tolerance (errors seen ~1e-6).

Horizon. Contacts make the dynamics chaotic: a float32 rounding difference grows with every
impact. The multi-step test holds `TRAJ_ATOL = 1e-3` on every observation entry for
`HORIZON[name]` steps: Hopper stays within it for ~100 steps (0.8 s), HalfCheetah, whose six
feet/shins hit the floor often, for ~3 steps on the worst of the trajectories (median ~20).
The test prints the per-step largest and median error and the step at which each first
exceeds the tolerance.

Which physics modes step here. An MJX step is one compiled program per solver cap (MJX's caps
are static), and a Hopper step costs about a minute to compile on the CI CPU, so the compiled
tests run one mode per env: Hopper at `solver 4:1` (the lowest caps a preset uses,
`hopper-vec50`) and HalfCheetah at `fast` (its presets'). The other modes differ from these only
in the solver's caps, which `test_models_are_gymnasiums_but_for_the_solver_caps` checks without
compiling: every field of every mode's MJX model, static or array, equals that of Gymnasium's
own model but the two caps. The one-step and trajectory errors of every mode are
`benchmarks/solver_fidelity.py`'s (faithful, 4:8 and 4:1 all 6.15e-6 one-step on Hopper,
RESULTS.md); `MBPO_PARITY_ALL_MODES=1` also steps faithful and `fast` Hopper and faithful
HalfCheetah here.
"""

from __future__ import annotations

import os

import gymnasium as gym
import jax
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.base import solver_caps
from envs.parity import GYM_ID, GymnasiumPair

ONE_STEP_ATOL = 2e-4
TRAJ_ATOL = 1e-3
HORIZON = {"hopper": 50, "halfcheetah": 3}  # the same for every mode (solver_fidelity.py)
N_STATES = 24
N_TRAJ = 12
T_TRAJ = 60


MODES = [("hopper", "solver 4:1"), ("halfcheetah", "fast")]
if os.environ.get("MBPO_PARITY_ALL_MODES") == "1":
    MODES += [("hopper", "faithful"), ("hopper", "fast"), ("halfcheetah", "faithful")]


@pytest.fixture(scope="module", params=MODES, ids=[f"{n}-{p}" for n, p in MODES])
def case(request, jit_many_steps):
    name, physics = request.param
    # the trajectory test runs the step 60 times: compiled for running (conftest.py)
    return GymnasiumPair(name, physics=physics, step_compiler_options=jit_many_steps.options)


@pytest.mark.parametrize("name", sorted(GYM_ID))
@pytest.mark.parametrize("physics", ["faithful", "fast", "solver 4:1", "solver 2:3"])
def test_models_are_gymnasiums_but_for_the_solver_caps(name, physics):
    gym_env = gym.make(GYM_ID[name]).unwrapped
    env = envs.make(name, physics=physics)
    ours, theirs = env.mjx_model, mjx.put_model(gym_env.model)
    # faithful keeps Gymnasium's own caps (100:50)
    caps = solver_caps(physics) or (theirs.opt.iterations, theirs.opt.ls_iterations)
    assert (ours.opt.iterations, ours.opt.ls_iterations) == caps
    # the static fields (integrator, solver, caps, sizes) live in the tree structure, the
    # numbers (timestep, tolerances, masses, geometry) in its leaves
    theirs = theirs.replace(
        opt=theirs.opt.replace(iterations=ours.opt.iterations, ls_iterations=ours.opt.ls_iterations)
    )
    assert jax.tree.structure(ours) == jax.tree.structure(theirs)
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(ours), jax.tree.leaves(theirs), strict=True
    ):
        np.testing.assert_array_equal(
            np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path)
        )
    assert env.frame_skip == gym_env.frame_skip
    assert env.dt == pytest.approx(gym_env.dt)


def test_one_step_matches_gymnasium(case):
    rng = np.random.default_rng(1)
    qpos, qvel = case.random_states(rng, N_STATES)
    actions = rng.uniform(-1.0, 1.0, (1, N_STATES, case.env.action_size))
    obs_g, rew_g, term_g, ncon = case.gym_rollout(qpos, qvel, actions)
    obs_m, rew_m, term_m = case.mjx_rollout(qpos, qvel, actions)
    obs_err = np.abs(obs_m - obs_g).max()
    rew_err = np.abs(rew_m - rew_g).max()
    print(
        f"\n[{case.name}, {case.env.physics}] one step, {N_STATES} states "
        f"({(ncon > 0).sum()} in floor contact): "
        f"max |obs err| {obs_err:.2e}, max |reward err| {rew_err:.2e}, "
        f"termination mismatches {(term_m != term_g).sum()}"
    )
    assert (ncon > 0).mean() >= 0.25, "too few contact states to test contact dynamics"
    np.testing.assert_allclose(obs_m, obs_g, atol=ONE_STEP_ATOL, rtol=0)
    np.testing.assert_allclose(rew_m, rew_g, atol=ONE_STEP_ATOL, rtol=0)
    np.testing.assert_array_equal(term_m, term_g)


def test_trajectory_stays_close(case):
    rng = np.random.default_rng(2)
    qpos, qvel = case.trajectory_states(rng, N_TRAJ)
    actions = rng.uniform(-1.0, 1.0, (T_TRAJ, N_TRAJ, case.env.action_size))
    obs_g, _, term_g, _ = case.gym_rollout(qpos, qvel, actions)
    # at the one-step test's batch, so both tests run the same compiled step
    obs_m, _, term_m = case.mjx_rollout(qpos, qvel, actions, batch=N_STATES)
    err = np.abs(obs_m - obs_g).max(axis=-1)  # [T, n]
    worst, median = err.max(axis=1), np.median(err, axis=1)

    def first_exceed(e):
        over = np.nonzero(e > TRAJ_ATOL)[0]
        return int(over[0]) + 1 if len(over) else f">{T_TRAJ}"

    shown = [k for k in (1, 2, 3, 5, 10, 20, 30, 50, 60) if k <= T_TRAJ]
    print(
        f"\n[{case.name}] trajectory of {T_TRAJ} steps x {N_TRAJ}: "
        + ", ".join(f"t={k}: max {worst[k - 1]:.1e} med {median[k - 1]:.1e}" for k in shown)
        + f"\n[{case.name}] first step over {TRAJ_ATOL:g}: worst trajectory "
        f"{first_exceed(worst)}, median {first_exceed(median)}; "
        f"termination agrees for {int((term_m == term_g).all(axis=1).sum())}/{T_TRAJ} steps"
    )
    h = HORIZON[case.name]
    assert worst[:h].max() <= TRAJ_ATOL
    np.testing.assert_array_equal(term_m[:h], term_g[:h])
