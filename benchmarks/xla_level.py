"""Compile and run time of two test-suite programs at each LLVM optimisation level.

The test suite compiles at `--xla_backend_optimization_level=0` and passes level 1 as a
compile option to the programs that run many MJX steps (tests/conftest.py, `jit_many_steps`).
This measures why, on the machine it runs on, with the persistent compilation cache off:

- a point-mass MBPO epoch (2 seeds): compile only (the suite's most repeated kind of program);
- a Hopper step (`solver 4:1`, batch 24, as tests/test_env_parity.py runs it): compile with
  the first step, then `--steps` more steps.

Each level is a compile option of its own program (`jax.jit(..., compiler_options=...)`), and
"flags" is the level that XLA_FLAGS gives (no option), so both routes are measured.

    python benchmarks/xla_level.py --levels flags 0 1 --out level.json
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def _options(level: str) -> dict | None:
    return None if level == "flags" else {"xla_backend_optimization_level": int(level)}


def epoch_compile_s(level: str) -> float:
    """Seconds to compile the point-mass MBPO epoch for 2 seeds at `level`."""
    from mbpo_jax.config import preset
    from mbpo_jax.mbpo import MBPO

    algo = MBPO(preset("point_mass").validate())
    state = jax.eval_shape(lambda: algo.init(seeds=[0, 1]))
    lowered = jax.jit(algo._train_epoch).lower(state)
    t0 = time.perf_counter()
    lowered.compile(compiler_options=_options(level))
    return time.perf_counter() - t0


def hopper_step_s(level: str, steps: int) -> tuple[float, float]:
    """(compile and first step, `steps` more steps) in seconds for Hopper at batch 24."""
    import envs

    env = envs.make("hopper", physics="solver 4:1")
    batch = 24
    qpos = np.tile(env.mj_model.qpos0.astype(np.float32), (batch, 1))
    state = jax.jit(jax.vmap(env.reset_to))(jnp.asarray(qpos), jnp.zeros((batch, env.mj_model.nv)))
    action = jnp.zeros((batch, env.action_size))
    step = jax.jit(jax.vmap(env.step), compiler_options=_options(level))
    t0 = time.perf_counter()
    state = jax.block_until_ready(step(state, action))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state = step(state, action)
    jax.block_until_ready(state)
    return first, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--levels", nargs="+", default=["flags", "0", "1"])
    p.add_argument("--steps", type=int, default=5, help="Hopper steps timed after the first")
    p.add_argument("--skip-hopper", action="store_true", help="the epoch compile only")
    p.add_argument("--out")
    args = p.parse_args(argv)
    for level in args.levels:
        if level != "flags" and not level.isdigit():
            raise SystemExit(f"unknown level {level!r}: use 'flags' or 0-3")
    jax.config.update("jax_enable_compilation_cache", False)

    from mbpo_jax.logger import write_results

    flags = os.environ.get("XLA_FLAGS", "")
    print(f"# XLA_FLAGS={flags!r}; {jax.devices()[0].platform}")
    rows = []
    for level in args.levels:
        row = {"level": level, "xla_flags": flags, "epoch_compile_s": epoch_compile_s(level)}
        if not args.skip_hopper:
            first, more = hopper_step_s(level, args.steps)
            row |= {"hopper_first_step_s": first, "hopper_steps": args.steps, "hopper_s": more}
        rows.append(row)
        line = f"level {level:>5s}: epoch compile {row['epoch_compile_s']:6.1f} s"
        if not args.skip_hopper:
            line += f", Hopper compile+1 {first:6.1f} s, {args.steps} steps {more:7.2f} s"
        print(line, flush=True)
        if args.out:
            write_results(args.out, rows, args)
    return rows


if __name__ == "__main__":
    main()
