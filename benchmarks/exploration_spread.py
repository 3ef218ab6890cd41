"""How widely a run's initial data spread: D_env's exploration rows, read from its checkpoint.

MAX (`init_exploration=max`) exists to gather more varied data than a random policy. This
reads the newest checkpoint of each `mbpo-train` run directory given and reports, per seed,
the spread of the observations in D_env's rows `[start, init_exploration_steps)` (`start`
defaults to MAX's `exploration.random_steps`, where its own policy takes over, so a random run
and a MAX run of the same settings are compared over the same rows):

    python3 benchmarks/exploration_spread.py RUN_RANDOM RUN_MAX --start 100 --out spread.json

Per seed: the observations' standard deviation (each dimension's, averaged), their largest
absolute value, and the number of distinct cells of a grid of side `--cell` they visit. The
rows count transitions, as `init_exploration_steps` does (with `num_envs` > 1 a vectorised
step writes `num_envs` consecutive rows), and D_env holds them in the order they were taken.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np


def spread(obs: np.ndarray, cell: float) -> dict[str, float]:
    """Spread of observations `obs` [N, D]: mean per-dimension std, max |obs|, cells visited."""
    cells = np.unique(np.floor(obs / cell).astype(np.int64), axis=0)
    return {
        "std": float(np.mean(np.std(obs, axis=0))),
        "abs_max": float(np.max(np.abs(obs))),
        "cells": int(cells.shape[0]),
    }


def run_spread(run_dir: str, start: int | None, cell: float) -> dict:
    """The per-seed spread of one run's exploration rows (see the module docstring)."""
    from mbpo_jax import checkpoint
    from mbpo_jax.mbpo import MBPO
    from scripts.train import read_run

    config, seeds = read_run(run_dir)
    first = config.exploration.random_steps if start is None else start
    stop = config.init_exploration_steps
    if not 0 <= first < stop:
        raise ValueError(f"--start {first} is not in [0, init_exploration_steps={stop})")
    template = jax.eval_shape(lambda: MBPO(config).init(seeds))
    # D_env's observations alone, not the whole state (D_model is most of it)
    step, obs = checkpoint.restore_part(
        os.path.join(run_dir, "checkpoints"), template, lambda s: s.seeds.env_buffer.data.obs
    )
    obs = np.asarray(obs)  # [S, capacity, D]
    per_seed = [spread(obs[i, first:stop], cell) for i in range(len(seeds))]
    summary = {k: float(np.mean([p[k] for p in per_seed])) for k in per_seed[0]}
    return {
        "run": run_dir,
        "init_exploration": config.init_exploration,
        "checkpoint_epoch": int(step),
        "rows": [first, stop],
        "seeds": list(seeds),
        "per_seed": per_seed,
        "mean": summary,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="mbpo-train run directories")
    p.add_argument("--start", type=int, default=None, help="first row (default: MAX's)")
    p.add_argument("--cell", type=float, default=0.1, help="grid side for the cell count")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    results = []
    for run_dir in args.runs:
        r = run_spread(run_dir, args.start, args.cell)
        results.append(r)
        m = r["mean"]
        print(
            f"{run_dir}: {r['init_exploration']}, rows {r['rows'][0]}-{r['rows'][1]} of "
            f"{len(r['seeds'])} seeds: std {m['std']:.3f}, |obs| max {m['abs_max']:.3f}, "
            f"cells {m['cells']:.1f}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"cell": args.cell, "runs": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
