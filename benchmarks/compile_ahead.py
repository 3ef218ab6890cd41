"""Time to compile MBPO's two programs (the epoch and the evaluation): in turn, or side by side.

`MBPO.compile` lowers both programs and then compiles them in two threads, since XLA compiles a
program mostly on one thread and releases the GIL meanwhile. This benchmark measures that against
the same call compiling them one after the other (`parallel=False`), each mode in a fresh
process (so neither finds the other's programs in a cache) with the persistent compilation cache
off. Nothing runs: the state is built with `jax.eval_shape`.

    python benchmarks/compile_ahead.py --preset hopper-cpu-quick --seeds 1 --out compile.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

MODES = ("sequential", "parallel")


def worker(preset_name: str, seeds: int, mode: str, overrides: list[str]) -> dict:
    import jax

    from mbpo_jax.config import override, preset
    from mbpo_jax.mbpo import MBPO

    jax.config.update("jax_enable_compilation_cache", False)
    algo = MBPO(override(preset(preset_name), overrides).validate())
    state = jax.eval_shape(lambda: algo.init(seeds))
    seconds = algo.compile(state, parallel=mode == "parallel")
    return {
        "preset": preset_name,
        "seeds": seeds,
        "mode": mode,
        "seconds": seconds,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="hopper-cpu-quick")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--out")
    p.add_argument("--worker", choices=MODES, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.preset, args.seeds, args.worker, args.overrides)))
        return 0

    from mbpo_jax.logger import write_results

    rows = []
    for mode in args.modes:
        cmd = [sys.executable, __file__, "--worker", mode, "--preset", args.preset]
        cmd += ["--seeds", str(args.seeds)] + [f"--set={o}" for o in args.overrides]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise SystemExit(f"compile_ahead: the {mode} worker failed:\n{done.stderr[-2000:]}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"# {row['preset']}, {row['seeds']} seed(s), {mode}: {row['seconds']:.1f} s")
        if args.out:
            write_results(args.out, rows, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
