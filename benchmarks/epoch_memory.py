"""Device memory of the fused MBPO epoch, from the compiler, without running it.

For each seed count S this compiles `MBPO.train_epoch` for the preset's state shapes (built with
`jax.eval_shape`, so nothing is allocated) and reports what XLA's buffer assignment needs:

- state: the train state (D_env, D_model, ensemble, SAC, env states), donated and reused for
  the output, so it is counted once;
- temp: the epoch's temporaries (rollout activations, SAC batches, loop carries);
- total = state + temp, the estimate of the epoch's peak (the allocator's real peak adds
  fragmentation and whatever else the process keeps, e.g. an evaluation's buffers).

It also counts copies, inside the compiled program, of arrays the size of a D_model leaf: a
copy there means a whole buffer is duplicated (e.g. a loop body that selects between old and
new carries), which costs memory and bandwidth at every loop iteration.

    python benchmarks/epoch_memory.py --preset hopper --seeds 1,4,8,16 --out mem.json
"""

from __future__ import annotations

import argparse
import re
import time

import jax
import numpy as np

from mbpo_jax.config import override, preset
from mbpo_jax.logger import write_results
from mbpo_jax.mbpo import MBPO

GIB = 2**30


def _bytes(tree) -> int:
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(tree)))


def buffer_copies(hlo: str, rows: int) -> int:
    """Copy instructions in `hlo` whose result has a dimension of `rows` (a buffer's capacity)."""
    pattern = re.compile(r"= \w+\[([\d,]*)\]\S* copy\(")
    count = 0
    for m in pattern.finditer(hlo):
        if str(rows) in m.group(1).split(","):
            count += 1
    return count


def measure(algo: MBPO, seeds: int) -> dict:
    t0 = time.perf_counter()
    shapes = jax.eval_shape(lambda: algo.init(seeds))
    compiled = algo._train_epoch_jit.lower(shapes).compile()
    mem = compiled.memory_analysis()
    state = _bytes(shapes)
    temp = int(mem.temp_size_in_bytes) if mem is not None else None
    return {
        "seeds": seeds,
        "state_gib": state / GIB,
        "model_buffer_gib": _bytes(shapes.seeds.model_buffer) / GIB,
        "env_buffer_gib": _bytes(shapes.seeds.env_buffer) / GIB,
        "temp_gib": None if temp is None else temp / GIB,
        "total_gib": None if temp is None else (state + temp) / GIB,
        "model_buffer_copies": buffer_copies(compiled.as_text(), algo.config.model_capacity),
        "compile_s": time.perf_counter() - t0,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--preset", default="hopper")
    p.add_argument("--seeds", default="1,4,8", help="comma-separated seed counts")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    config = override(preset(args.preset), args.set).validate()
    algo = MBPO(config)
    rows = []
    print(f"# {args.preset} on {jax.devices()[0].platform}, model capacity {config.model_capacity}")
    for s in (int(x) for x in args.seeds.split(",")):
        row = measure(algo, s)
        rows.append(row)
        print(
            f"seeds {s:3d}: state {row['state_gib']:.2f} GiB (D_model "
            f"{row['model_buffer_gib']:.2f}) + temp {row['temp_gib']:.2f} = "
            f"{row['total_gib']:.2f} GiB; D_model copies {row['model_buffer_copies']}; "
            f"compile {row['compile_s']:.1f} s",
            flush=True,
        )
        if args.out:
            write_results(args.out, rows, args)


if __name__ == "__main__":
    main()
