"""Recorded episodes of a backflip HalfCheetah run's policy: return, rooty range, net rotation.

A flip return can come from turning or from gaming the reward (session BM found a policy that
rocked for 36-43 a return under the end-of-step velocity reward), so the figures that tell
them apart are the root's angle over the episode, not the return alone:

    python3 benchmarks/flip_episodes.py RUN_DIR --episodes 3 --out flip.json

Each episode is `evaluation.record_episode` of the deterministic policy of the run's first
seed (or `--seed`) from its last checkpoint (or `--step`), reset key `--reset-seed + i`, act
key `--act-seed + i`. The policy parameters alone are read (`checkpoint.restore_part`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import jax
import numpy as np


def flip_task(env):
    """The `HalfCheetahFlip` inside `env`'s wrappers (Brax wrappers keep theirs in `.env`)."""
    while not hasattr(env, "flip_sign"):
        if not hasattr(env, "env"):
            raise ValueError(f"{type(env).__name__} is not the backflip HalfCheetah")
        env = env.env
    return env


def episodes(
    run: str, num: int, seed: int | None, step: int | None, reset_seed: int, act_seed: int
):
    from mbpo_jax import checkpoint
    from mbpo_jax.evaluation import record_episode
    from mbpo_jax.mbpo import MBPO
    from scripts.train import read_run

    config, seeds = read_run(run)
    if config.env != "halfcheetah_flip":
        raise ValueError(f"{run} is a run of {config.env}, not halfcheetah_flip")
    seed = seeds[0] if seed is None else seed
    if seed not in seeds:
        raise ValueError(f"--seed {seed} is not one of the run's seeds {seeds}")
    algo = MBPO(config)
    task = flip_task(algo.env)
    template = jax.eval_shape(lambda: algo.init(seeds))
    epoch, params = checkpoint.restore_part(
        os.path.join(run, "checkpoints"), template, lambda s: s.seeds.sac.policy_params, step
    )
    one = jax.tree.map(lambda x: x[seeds.index(seed)], params)

    def policy(obs, key):
        return algo.sac.act(one, obs, key, True)

    record = jax.jit(lambda rk, ak: record_episode(algo.env, policy, rk, ak, config.episode_length))
    rows = []
    for i in range(num):
        tr = jax.device_get(
            record(jax.random.PRNGKey(reset_seed + i), jax.random.PRNGKey(act_seed + i))
        )
        n = int(tr.length)
        rooty = np.asarray(tr.qpos[: n + 1, 2], dtype=np.float64)
        net = float(rooty[-1] - rooty[0])
        rows.append(
            {
                "return": float(np.sum(tr.rewards)),
                "length": n,
                "rooty_min": float(rooty.min()),
                "rooty_max": float(rooty.max()),
                "net_rotation": net,
                "backflips": task.flip_sign * net / (2 * math.pi),
                # the rotation term's share of the return (the rest is the control cost)
                "rotation_return": task.flip_reward_weight * task.flip_sign * net / task.dt,
            }
        )
    return {
        "run": run,
        "seed": seed,
        "checkpoint_epoch": epoch,
        "env_steps": epoch * config.steps_per_epoch,
        "episodes": rows,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a run directory of mbpo-train on halfcheetah_flip")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=None, help="which of the run's seeds (its first)")
    p.add_argument("--step", type=int, default=None, help="checkpoint epoch (the last)")
    p.add_argument("--reset-seed", type=int, default=100)
    p.add_argument("--act-seed", type=int, default=200)
    p.add_argument("--out", help="write the episodes as JSON here")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error(f"--episodes must be positive, got {args.episodes}")
    try:
        got = episodes(
            args.run, args.episodes, args.seed, args.step, args.reset_seed, args.act_seed
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"flip_episodes: {e}", file=sys.stderr)
        return 2
    print(
        f"{args.run}: seed {got['seed']}, checkpoint {got['checkpoint_epoch']} "
        f"({got['env_steps']} env steps)"
    )
    for i, r in enumerate(got["episodes"]):
        print(
            f"  episode {i}: return {r['return']:8.1f}  length {r['length']}  rooty "
            f"[{r['rooty_min']:.2f}, {r['rooty_max']:.2f}] rad  net rotation "
            f"{r['net_rotation']:.2f} rad ({r['backflips']:.2f} backflips, "
            f"{r['rotation_return']:.1f} of the return)"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(got, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
