"""What reading a run's policies costs: the whole checkpoint against `checkpoint.restore_part`.

`mbpo-eval` needs the seeds' policy parameters, a fraction of a megabyte, from checkpoints
that hold the replay buffers too (over a gigabyte of arrays for two seeds of the Hopper
preset). Each read runs in a fresh child process, so its peak resident memory is its own:

    python3 benchmarks/checkpoint_read.py --preset hopper --seeds 2 --out read.json
    python3 benchmarks/checkpoint_read.py --run runs/hopper      # a trained run's checkpoint

Without `--run`, a run directory is made in a temporary folder from the preset's initial
state (`MBPO.init`) with both replay buffers filled with random numbers, as a trained run's
full buffers are (a buffer of zeros compresses to almost nothing on disk: 9 MB for the
1,288 MiB of two Hopper seeds, read in 2.1-3.0 s against 4.2-4.3 s filled, session BL).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("whole", "part")


def _policy(state):
    return state.seeds.sac.policy_params


def peak_rss_mib() -> float:
    """This process's peak resident memory (VmHWM). Not `getrusage`'s `ru_maxrss`, which
    Linux carries across fork and exec: a child of the process that made the run would start
    at its parent's peak (the whole read's increase then read +0 MiB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def read_once(run_dir: str, mode: str) -> dict:
    """One read of the newest checkpoint's policies, in this process; sizes in MiB."""
    from mbpo_jax import checkpoint
    from mbpo_jax.mbpo import MBPO
    from scripts.train import read_run

    config, seeds = read_run(run_dir)
    template = jax.eval_shape(lambda: MBPO(config).init(seeds))
    ckpt = os.path.join(run_dir, "checkpoints")
    rss0 = peak_rss_mib()
    t0 = time.perf_counter()
    if mode == "whole":
        step, state = checkpoint.restore(ckpt, template)
        params = _policy(state)
    else:
        step, params = checkpoint.restore_part(ckpt, template, _policy)
    params = jax.block_until_ready(params)
    seconds = time.perf_counter() - t0
    rss1 = peak_rss_mib()

    def mib(tree):
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)) / 2**20

    return {
        "mode": mode,
        "checkpoint_epoch": step,
        "seeds": len(seeds),
        "state_mib": mib(template),
        "policy_mib": mib(params),
        "seconds": seconds,
        "peak_rss_increase_mib": rss1 - rss0,
        # the same parameters either way: a checksum of every leaf
        "policy_sum": float(sum(np.asarray(x, np.float64).sum() for x in jax.tree.leaves(params))),
    }


def make_run(out: str, preset_name: str, num_seeds: int) -> None:
    """A run directory holding `preset_name`'s initial state as checkpoint 0."""
    from mbpo_jax import checkpoint
    from mbpo_jax.config import preset
    from mbpo_jax.mbpo import MBPO
    from scripts.train import write_run_config

    config = preset(preset_name).validate()
    seeds = list(range(num_seeds))
    state = MBPO(config).init(seeds)
    key = jax.random.PRNGKey(0)

    def fill(buf):
        leaves, treedef = jax.tree.flatten(buf.data)
        keys = jax.random.split(key, len(leaves))
        filled = [
            jax.random.normal(k, x.shape, x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
            for x, k in zip(leaves, keys, strict=True)
        ]
        return buf.replace(data=jax.tree.unflatten(treedef, filled))

    seeds_state = state.seeds.replace(
        env_buffer=fill(state.seeds.env_buffer), model_buffer=fill(state.seeds.model_buffer)
    )
    state = state.replace(seeds=seeds_state)
    write_run_config(out, config, seeds)
    checkpoint.save(os.path.join(out, "checkpoints"), 0, state)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="an mbpo-train run directory (default: make one)")
    p.add_argument("--preset", default="hopper", help="preset of the run made without --run")
    p.add_argument("--seeds", type=int, default=2, help="seeds of the run made without --run")
    p.add_argument("--out", help="write the rows as JSON here")
    p.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(read_once(args.run, args.child)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.run
        if run_dir is None:
            run_dir = os.path.join(tmp, "run")
            make_run(run_dir, args.preset, args.seeds)
        rows = []
        for mode in MODES:
            cmd = [sys.executable, os.path.abspath(__file__), "--run", run_dir, "--child", mode]
            done = subprocess.run(cmd, capture_output=True, text=True, check=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            row["run"] = args.run or f"{args.preset} init, {args.seeds} seed(s)"
            rows.append(row)
            print(
                f"{mode:>5}: state {row['state_mib']:.1f} MiB, policies {row['policy_mib']:.3f} "
                f"MiB, read in {row['seconds']:.2f} s, "
                f"peak memory +{row['peak_rss_increase_mib']:.0f} MiB",
                flush=True,
            )
            if args.out:
                with open(args.out, "w") as f:
                    json.dump(rows, f, indent=1)
    if rows[0]["policy_sum"] != rows[1]["policy_sum"]:
        raise SystemExit("the two reads gave different policies")
    return 0


if __name__ == "__main__":
    sys.exit(main())
