"""The dynamics fit's minibatch loop: time per minibatch step against `steps_per_trip`.

`DynamicsEnsemble.fit` runs its minibatches in a `lax.while_loop` whose trip count depends on
the data size. On a GPU every trip reads the loop predicate back to the host, which drains the
launch queue; `EnsembleConfig.steps_per_trip` takes that many minibatch steps per trip (a
fixed-length inner scan, idle steps masked). On the H100 the round trips proved cheaper than
the idle steps (8 a trip was 3.8% slower than 1, benchmarks/RESULTS.md), so the default is 1.

This benchmark fits the MBPO Hopper ensemble (7 members of 4x200, batch 256, inputs 11 + 3,
targets 11 + 1) on random data of each --rows size for exactly --epochs epochs (early stopping
off), for each --steps-per-trip value and --seeds seeds vmapped, and reports milliseconds per
minibatch step (one step of all members of all seeds). Compilation is excluded (one warm-up
call); median of --repeats calls. It also counts the kernels of one minibatch step: the
innermost while body of the compiled fit (`sac_update.innermost_loop_kernels`; with
steps_per_trip above 1, the inner scan's body), with its copies apart, since a copy of a
loop-carried buffer is a launch that does no arithmetic.

    python benchmarks/fit_loop.py --rows 20000 100000 --steps-per-trip 1 8 --seeds 1 4
    python benchmarks/fit_loop.py --rows 2000 --epochs 2 --steps-per-trip 1 8   # CPU check
    python benchmarks/fit_loop.py --rows 20000 100000 --steps-per-trip 1 --adam tree flat
    python benchmarks/fit_loop.py --rows 2000 --capacity 125000 --steps-per-trip 1 --seeds 1 8

With --capacity the buffer holds --rows valid rows of a larger capacity, as early in an MBPO
run (D_env's capacity is the run's total steps): the cost that scales with the capacity, not
with the data, shows up there.

With --trace DIR each row fits once more under `jax.profiler`, and the row records the device
time per minibatch step by kernel name (`trace_summary.py`; a CPU trace has no device
kernels). Keep DIR out of what a GPU call brings back: a trace runs to megabytes.

    python benchmarks/fit_loop.py --rows 20000 --seeds 1 8 --adam flat --trace /tmp/fit_trace

--trips says how the vmapped seeds' minibatch loop counts its trips: `batched` (each seed its
own count, so the loop predicate is batched and XLA selects every loop-carried buffer between
its old and new value each step) or `shared` (one count over the seed axis, `fit(...,
axis_name=...)`, as MBPO fits since session X) or `compact` (`model_fit.fit_seeds`, as MBPO
fits with `compact_fits`: the seeds' epochs in phases of narrowing width as they stop, the
widths halving) or `compact_every` (a phase for each seed that stops, `compact_widths="every"`);
with --patience and --data system the seeds stop apart, and `seed_epochs` records where).
--holdout-chunk sets
`EnsembleConfig.holdout_chunk` (0: the whole padded holdout in one pass after each epoch).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from mbpo_jax import model_fit, replay
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig
from mbpo_jax.logger import write_results
from mbpo_jax.precision import MATMUL_DTYPES
from mbpo_jax.types import Transition

sys.path.insert(0, str(Path(__file__).resolve().parent))
import trace_summary  # sibling scripts, as sac_inloop.py imports them
from sac_update import innermost_loop_kernels

OBS, ACT = 11, 3


def _buffer(key, rows: int, capacity: int = 0, data: str = "random") -> replay.ReplayBuffer:
    """D_env of `rows` transitions: pure noise ("random"), or ("system") one fixed smooth
    system, s' = s + 0.1 tanh(s W + a V) plus noise and r = mean(s) plus noise, which a fit
    learns over tens of epochs, so that early stopping ends the seeds' fits apart."""
    k = jax.random.split(key, 4)
    obs = jax.random.normal(k[0], (rows, OBS))
    action = jax.random.uniform(k[1], (rows, ACT), minval=-1, maxval=1)
    if data == "random":
        reward = jax.random.normal(k[2], (rows,))
        next_obs = jax.random.normal(k[3], (rows, OBS))
    else:
        w, v = jax.random.split(jax.random.PRNGKey(123))  # the same system for every seed
        drift = jnp.tanh(
            obs @ jax.random.normal(w, (OBS, OBS)) + action @ jax.random.normal(v, (ACT, OBS))
        )
        noise = 0.01 * jax.random.normal(k[3], (rows, OBS + 1))
        next_obs = obs + 0.1 * drift + noise[:, :OBS]
        reward = obs.mean(-1) + noise[:, OBS]
    data = Transition(
        obs=obs, action=action, reward=reward, next_obs=next_obs, terminal=jnp.zeros((rows,))
    )
    example = jax.tree.map(lambda x: x[0], data)
    return replay.insert(replay.init(example, max(rows, capacity)), data)


def time_fit(
    rows: int,
    spt: int,
    seeds: int,
    epochs: int,
    repeats: int,
    capacity: int = 0,
    adam="tree",
    trace_dir: str | None = None,
    trips: str = "batched",
    holdout_chunk: int = EnsembleConfig.holdout_chunk,
    matmul: str = "float32",
    patience: int = 0,
    data: str = "random",
) -> dict:
    # patience 0: above the epoch cap, so every member trains exactly `epochs` epochs
    cfg = dataclasses.replace(
        EnsembleConfig(),
        max_epochs=epochs,
        patience=patience or epochs + 1,
        steps_per_trip=spt,
        flat_adam=adam.startswith("flat"),
        moments_barrier=adam.endswith("_barrier"),
        holdout_chunk=holdout_chunk,
        matmul_dtype=matmul,
    )
    model = DynamicsEnsemble(cfg, OBS, ACT)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    states = jax.jit(jax.vmap(model.init))(keys)
    bufs = jax.jit(jax.vmap(lambda k: _buffer(k, rows, capacity, data)))(keys)
    t0 = time.perf_counter()
    if trips.startswith("compact"):  # the seeds' fits narrowing as they stop (compact_fits)
        schedule = "every" if trips == "compact_every" else "halving"
        fit_fn = functools.partial(model_fit.fit_seeds, model, schedule=schedule)
    else:
        axis = "seeds" if trips == "shared" else None
        fit_fn = jax.vmap(functools.partial(model.fit, axis_name=axis), axis_name="seeds")
    fit = jax.jit(fit_fn).lower(states, bufs, keys).compile()
    _, m = jax.block_until_ready(fit(states, bufs, keys))
    compile_s = time.perf_counter() - t0
    # the minibatch loop is the fit's innermost while loop: one trip is steps_per_trip steps
    body, kernels = innermost_loop_kernels(fit.as_text())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fit(states, bufs, keys))
        times.append(time.perf_counter() - t0)
    n_train = int(m["num_train"][0])
    steps = epochs * -(-n_train // cfg.batch_size)
    if patience:  # the seeds stop apart: the steps the loops ran (at whatever width)
        steps = int(m["loop_steps"][0])
    s = statistics.median(times)
    kernels_traced = trace_processes = None
    if trace_dir:
        # one more fit under the profiler (untimed: the profiler slows it), its device time
        # per minibatch step by kernel name
        kernels_traced, trace_processes = trace_summary.trace_per_step(
            trace_dir, lambda: jax.block_until_ready(fit(states, bufs, keys)), steps
        )
    return {
        "rows": rows,
        "capacity": max(rows, capacity),
        "steps_per_trip": spt,
        "adam": adam,
        "trips": trips,
        "holdout_chunk": holdout_chunk,
        "matmul": matmul,
        "seeds": seeds,
        "epochs": int(m["epochs"][0]),
        "patience": patience,
        "data": data,
        "seed_epochs": [int(e) for e in m["epochs"]],
        "minibatch_steps": steps,
        "fit_s": s,
        "ms_per_step": 1e3 * s / steps,
        "compile_s": compile_s,
        "times_s": times,
        "trip_kernels": sum(kernels.values()),
        "trip_kernels_by_op": dict(kernels),
        "trip_body": body,
        # per minibatch step, largest first (with --trace; none on a CPU)
        "traced_kernels_per_step": kernels_traced,
        "trace_processes": trace_processes,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--rows", type=int, nargs="+", default=[20_000, 100_000])
    p.add_argument("--steps-per-trip", type=int, nargs="+", default=[1, 8])
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument(
        "--capacity",
        type=int,
        default=0,
        help="buffer capacity (default: each --rows value): a fit early in a run, rows << capacity",
    )
    p.add_argument(
        "--adam",
        nargs="+",
        choices=["tree", "flat", "tree_barrier", "flat_barrier"],
        default=["tree"],
        help="Adam per parameter leaf (tree) or over one flat vector (EnsembleConfig.flat_adam); "
        "_barrier: with EnsembleConfig.moments_barrier",
    )
    p.add_argument(
        "--trips",
        nargs="+",
        choices=["batched", "shared", "compact", "compact_every"],
        default=["batched"],
        help="each vmapped seed its own minibatch-loop trip count, one shared count, or the "
        "seeds' fits narrowing as they stop (model_fit.fit_seeds, shared counts per phase; "
        "widths halving, or one phase for each seed that stops)",
    )
    p.add_argument(
        "--patience",
        type=int,
        default=0,
        help="early stopping's patience, --epochs the cap (0: off, every fit runs --epochs)",
    )
    p.add_argument(
        "--data",
        choices=["random", "system"],
        default="random",
        help="noise, or a smooth system the fits learn over tens of epochs (with --patience)",
    )
    p.add_argument(
        "--holdout-chunk",
        type=int,
        nargs="+",
        default=[EnsembleConfig.holdout_chunk],
        help="holdout rows evaluated per trip after each epoch (0: all in one pass)",
    )
    p.add_argument(
        "--matmul",
        nargs="+",
        default=["float32"],
        choices=list(MATMUL_DTYPES),
        help="the members' matrix products (EnsembleConfig.matmul_dtype)",
    )
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None)
    p.add_argument(
        "--trace",
        default=None,
        metavar="DIR",
        help="also trace one fit per row under DIR/<row> and list its device time per "
        "minibatch step by kernel (benchmarks/trace_summary.py)",
    )
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    dev = jax.devices()[0]
    print(
        f"fit of 7 x 4x200, batch 256, {a.epochs} epochs, capacity {a.capacity or 'rows'}; "
        f"{dev.platform} "
        f"{getattr(dev, 'device_kind', '')}"
    )
    print(
        f"{'rows':>8s} {'seeds':>5s} {'steps/trip':>10s} {'adam':>12s} {'trips':>7s} {'chunk':>5s} "
        f"{'matmul':>8s} "
        f"{'steps':>6s} {'fit s':>7s} "
        f"{'ms/step':>8s} {'kernels':>7s} {'copies':>6s}"
    )
    rows = []
    for n in a.rows:
        for seeds in a.seeds:
            grid = itertools.product(a.steps_per_trip, a.adam, a.trips, a.holdout_chunk, a.matmul)
            for spt, adam, trips, chunk, matmul in grid:
                tag = f"r{n}_s{seeds}_t{spt}_{adam}_{trips}_h{chunk}_{matmul}"
                trace_dir = a.trace and os.path.join(a.trace, tag)
                r = time_fit(
                    n,
                    spt,
                    seeds,
                    a.epochs,
                    a.repeats,
                    a.capacity,
                    adam=adam,
                    trace_dir=trace_dir,
                    trips=trips,
                    holdout_chunk=chunk,
                    matmul=matmul,
                    patience=a.patience,
                    data=a.data,
                )
                rows.append(r)
                print(
                    f"{n:8d} {seeds:5d} {spt:10d} {adam:>12s} {trips:>7s} {chunk:5d} {matmul:>8s} "
                    f"{r['minibatch_steps']:6d} "
                    f"{r['fit_s']:7.3f} "
                    f"{r['ms_per_step']:8.3f} {r['trip_kernels']:7d} "
                    f"{r['trip_kernels_by_op'].get('copy', 0):6d}",
                    flush=True,
                )
                if trace_dir:
                    traced = r["traced_kernels_per_step"]
                    lines = trace_summary.format_rows(traced, 8, unit="a step")
                    if not traced:
                        lines.append(f"trace processes: {r['trace_processes']}")
                    print("\n".join(lines), flush=True)
                if a.out:
                    write_results(a.out, rows, a)
    return rows


if __name__ == "__main__":
    main()
