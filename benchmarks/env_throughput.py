"""Environment throughput: env steps per second of the MJX environments.

For each environment, physics mode and batch size, one jitted `lax.scan` of `--steps` vmapped
env steps (random actions) is compiled (the compile time is reported apart) and then timed over
`--repeats` runs; the best run gives steps/s = batch * steps / seconds.

    python benchmarks/env_throughput.py --batch-sizes 1 128 4096 --steps 100 --out env.json

By default every registered environment except the toy point mass is measured, so new MJX
environments get a row automatically; one that fails to import or build is skipped with a
message.

On the CPU, batches above 2048 run in a child process with
`--xla_cpu_enable_concurrency_optimized_scheduler=false`: without it jaxlib 0.10.2's CPU runtime
never completes the Hopper and HalfCheetah steps at batch 4096 (every thread idle, the result never
signalled; benchmarks/RESULTS.md), while the same flag slows the small batches (Hopper at batch
4: 1,337 -> 872 steps/s), so it is not set for them. Each row records the XLA_FLAGS it ran under.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs
from mbpo_jax.logger import write_results

_NOT_MJX = {"point_mass"}
# the CPU hang workaround (module docstring)
CPU_LARGE_BATCH, CPU_LARGE_BATCH_FLAG = envs.CPU_LARGE_BATCH, envs.CPU_LARGE_BATCH_FLAG


def measure(env, batch: int, steps: int, repeats: int) -> dict[str, float]:
    """Compiles and times a scan of `steps` batched env steps.

    Returns:
        dict with compile_s (first call, including compile), best run_s, steps_per_s.
    """
    step = jax.vmap(env.step)

    @jax.jit
    def run(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return step(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    jax.block_until_ready(state.obs)
    t0 = time.perf_counter()
    out = run(state, jax.random.PRNGKey(1))
    jax.block_until_ready(out.obs)
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        out = run(state, jax.random.PRNGKey(2 + r))
        jax.block_until_ready(out.obs)
        best = min(best, time.perf_counter() - t0)
    return {"compile_s": compile_s, "run_s": best, "steps_per_s": batch * steps / best}


_FLAG_NAME = CPU_LARGE_BATCH_FLAG.split("=")[0]


def _xla_flags() -> str:
    return os.environ.get("XLA_FLAGS", "")


def _run_with_flag(args: argparse.Namespace, batch_sizes: list[int]) -> list[dict]:
    """The rows of `batch_sizes`, measured by this script in a child with the hang workaround."""
    print(f"# batches {batch_sizes}: in a child process with {CPU_LARGE_BATCH_FLAG}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rows.json")
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--envs",
            *args.envs,
            "--physics",
            *args.physics,
            "--solver",
            *args.solver,
            "--steps",
            str(args.steps),
            "--repeats",
            str(args.repeats),
            "--batch-sizes",
            *map(str, batch_sizes),
            "--out",
            out,
        ]
        env = dict(os.environ, XLA_FLAGS=f"{_xla_flags()} {CPU_LARGE_BATCH_FLAG}".strip())
        proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
        # its per-row lines, not its table (the parent prints one table for all rows)
        print(
            "".join(line for line in proc.stdout.splitlines(True) if line.startswith("# ")),
            end="",
            flush=True,
        )
        if not os.path.exists(out):
            print(f"# child for batches {batch_sizes} wrote no rows (exit {proc.returncode})")
            return []
        with open(out) as f:
            return json.load(f)["rows"]


def main(argv: list[str] | None = None) -> list[dict]:
    default_envs = [n for n in envs.names() if n not in _NOT_MJX]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=default_envs, help="environment names")
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 128, 4096])
    p.add_argument("--physics", nargs="*", default=["faithful", "fast"])
    p.add_argument("--steps", type=int, default=100, help="env steps per timed run")
    p.add_argument("--repeats", type=int, default=3, help="timed runs (the best is kept)")
    p.add_argument(
        "--solver",
        nargs="*",
        default=[],
        metavar="ITER:LS",
        help="extra rows with the solver capped at ITER Newton / LS line-search iterations",
    )
    p.add_argument("--out", type=str, default=None, help="write the rows as JSON here")
    p.add_argument(
        "--no-cpu-workaround",
        action="store_true",
        help=f"run large CPU batches in this process under the caller's XLA_FLAGS (to reproduce "
        f"the hang or probe other flags; without it batches above {CPU_LARGE_BATCH} get "
        f"{CPU_LARGE_BATCH_FLAG} in a child)",
    )
    args = p.parse_args(argv)
    large = [b for b in args.batch_sizes if b > CPU_LARGE_BATCH]
    child = None
    workaround = not args.no_cpu_workaround and _FLAG_NAME not in _xla_flags()
    if large and workaround and jax.default_backend() == "cpu":
        args.batch_sizes = [b for b in args.batch_sizes if b <= CPU_LARGE_BATCH]
        child = large

    device = jax.devices()[0]
    print(f"# device: {device.platform} {device.device_kind}; jax {jax.__version__}")
    rows = []
    variants = list(args.physics) + [f"solver {v}" for v in args.solver]
    for name in args.envs:
        for physics in variants:
            try:
                env = envs.make(name, physics=physics)
            except Exception as e:  # a missing / broken env must not stop the benchmark
                print(f"# skipping {name} ({physics}): {type(e).__name__}: {e}")
                break
            for batch in args.batch_sizes:
                r = measure(env, batch, args.steps, args.repeats)
                row = {"env": name, "physics": physics, "batch": batch, "steps": args.steps, **r}
                row["newton_loop"] = getattr(env, "newton_loop", None)
                row["xla_flags"] = _xla_flags()
                rows.append(row)
                if args.out:  # after every row, so a run stopped by a time cap keeps its rows
                    write_results(args.out, rows, args)
                print(
                    f"# {name:18s} {physics:14s} batch {batch:5d}: {r['steps_per_s']:12.0f} "
                    f"steps/s (compile {r['compile_s']:.1f} s)",
                    flush=True,
                )

    if child:
        rows += _run_with_flag(args, child)
        if args.out:
            write_results(args.out, rows, args)

    print()
    print("| env | physics | batch | env steps/s | compile (s) |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['env']} | {r['physics']} | {r['batch']} | {r['steps_per_s']:.0f} "
            f"| {r['compile_s']:.1f} |"
        )
    if args.out:
        print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
