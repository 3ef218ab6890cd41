"""Fidelity of capped Newton-solver settings against Gymnasium: is a cheaper setting still exact?

For each environment and each ITER:LS cap (Newton / line-search iterations, `MjxEnv.set_solver`),
this reports the largest one-step observation error against Gymnasium's MuJoCo from random states
(most in floor contact) and, over trajectories under identical random actions, the first step at
which the worst and the median trajectory leave `--traj-atol`. The same states and checks as
tests/test_env_parity.py (`envs.parity`). Speed is measured apart:
`python benchmarks/env_throughput.py --physics --solver ITER:LS ...`.

    python benchmarks/solver_fidelity.py --envs hopper --solver 4:8 4:2 4:1 3:6 2:8
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs
from envs.parity import GymnasiumPair
from mbpo_jax.logger import write_results


def first_exceed(err: np.ndarray, atol: float) -> int | None:
    """1-based first step where err [T] exceeds atol; None if it never does."""
    over = np.nonzero(err > atol)[0]
    return int(over[0]) + 1 if len(over) else None


def fidelity(pair: GymnasiumPair, states: int, traj: int, steps: int, atol: float) -> dict:
    rng = np.random.default_rng(1)
    qpos, qvel = pair.random_states(rng, states)
    actions = rng.uniform(-1.0, 1.0, (1, states, pair.env.action_size))
    obs_g, _, _, ncon = pair.gym_rollout(qpos, qvel, actions)
    obs_m, _, _ = pair.mjx_rollout(qpos, qvel, actions, batch=max(states, traj))
    rng = np.random.default_rng(2)
    qpos, qvel = pair.trajectory_states(rng, traj)
    actions = rng.uniform(-1.0, 1.0, (steps, traj, pair.env.action_size))
    traj_g, _, _, _ = pair.gym_rollout(qpos, qvel, actions)
    # one batch size for both rollouts: one compiled step
    traj_m, _, _ = pair.mjx_rollout(qpos, qvel, actions, batch=max(states, traj))
    err = np.abs(traj_m - traj_g).max(axis=-1)  # [T, n]
    return {
        "one_step_max_err": float(np.abs(obs_m - obs_g).max()),
        "contact_states": int((ncon > 0).sum()),
        "traj_first_exceed_worst": first_exceed(err.max(axis=1), atol),
        "traj_first_exceed_median": first_exceed(np.median(err, axis=1), atol),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah"])
    p.add_argument("--solver", nargs="+", default=["4:8", "4:2", "4:1", "3:6", "2:8"])
    p.add_argument("--states", type=int, default=24, help="one-step start states")
    p.add_argument("--trajectories", type=int, default=12)
    p.add_argument("--steps", type=int, default=60, help="trajectory length")
    p.add_argument("--traj-atol", type=float, default=1e-3)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    rows = []
    for name in args.envs:
        for cap in ["faithful", *args.solver]:
            env = envs.make(name)
            if cap != "faithful":
                it, ls = (int(x) for x in cap.split(":"))
                env.set_solver(it, ls)
            r = fidelity(
                GymnasiumPair(name, env=env),
                args.states,
                args.trajectories,
                args.steps,
                args.traj_atol,
            )
            rows.append({"env": name, "solver": cap, **r})
            print(
                f"# {name:12s} {cap:9s} one-step {r['one_step_max_err']:.2e} "
                f"({r['contact_states']}/{args.states} in contact); first step over "
                f"{args.traj_atol:g}: worst {r['traj_first_exceed_worst']}, median "
                f"{r['traj_first_exceed_median']}",
                flush=True,
            )
    if args.out:
        write_results(args.out, rows, args)
    return rows


if __name__ == "__main__":
    main()
