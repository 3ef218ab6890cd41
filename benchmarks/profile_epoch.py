"""Where an MBPO epoch's time goes: environment, model fitting, rollouts, SAC updates.

For each seed count S, this builds the preset, runs the random-exploration epochs, then times
(a) whole learning epochs of the fused `train_epoch` and (b) each phase compiled on its own
(`MBPO.profile_components`), and reports each against its floor measured in the same process:

- env: `steps_per_epoch` sequential physics steps of one environment per seed (the loop cannot
  go faster than the simulator at batch S);
- sac: the same number of updates of a bare SAC update (`SAC.update_many` alone, batches
  pre-sampled), i.e. without buffer sampling and the epoch's bookkeeping;
- rollout: the ensemble's forward passes alone (k x `rollout_batch_size` random-elite steps).

    python benchmarks/profile_epoch.py --preset hopper --seeds 1,4,8,16 --out prof.json
    python benchmarks/profile_epoch.py --preset hopper-cpu-quick --seeds 1 --epochs 1   # CPU
    python benchmarks/profile_epoch.py --preset hopper-vec --seeds 1 --no-split --set num_envs=25
    python benchmarks/profile_epoch.py --combine e10.json e25.json e50.json

Each timed epoch's model-fit minibatch steps are recorded with its time (`fit_steps`, counted
as `scripts.plot_curves --fit-cost` counts them: since session BG the steps the fits' compiled
loops ran, `model/loop_steps`, before that an estimate, short for several seeds' fits),
since the fits stop early after a varying number of epochs and so blur a comparison of whole
epochs. `--combine` reads such result files
(from several configurations whose fits are the same program, e.g. `--no-split` rows of
different `num_envs`) and splits every timed epoch by least squares into a fixed part per row
and one minibatch-step cost per fit program (`XLA_FLAGS`, seeds, ensemble): the rows' fixed
parts are their epochs with the fits taken out. Files written before `fit_steps` was recorded get
the steps from the fit schedule (`schedule_num_train`), which a test checks against the
recorded counts.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mbpo_jax.config import MBPOConfig, override, preset
from mbpo_jax.logger import peak_memory_gib, write_results
from mbpo_jax.mbpo import MBPO
from mbpo_jax.rollout import rollout_length
from scripts.plot_curves import fit_steps


def _time(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeats


_FIT_KEYS = ("model/epochs", "model/fits", "model/num_train", "model/loop_steps")


def schedule_num_train(cfg: MBPOConfig, epoch: int) -> tuple[int, float]:
    """The fits of learning epoch `epoch` (0 = the first after exploration) and their mean
    training rows, from the fit schedule alone.

    A fit runs when the learned transitions are a multiple of `model_train_freq`
    (`MBPO._train_epoch`), on D_env's size then less its holdout split, min(floor(size *
    holdout_ratio), max_holdout) rows (`DynamicsEnsemble.fit`; float32 as there).

    Returns:
        (number of fits, mean num_train over them); (0, nan) for an epoch without a fit.
    """
    explore_epochs = -(-cfg.init_exploration_steps // cfg.steps_per_epoch)
    start = (explore_epochs + epoch) * cfg.steps_per_epoch
    sizes = [
        s
        for s in range(start, start + cfg.steps_per_epoch)
        if s >= cfg.init_exploration_steps
        and (s - cfg.init_exploration_steps) % cfg.model_train_freq == 0
    ]
    if not sizes:
        return 0, float("nan")
    e = cfg.ensemble
    ratio = np.float32(e.holdout_ratio)
    hold = [min(int(np.floor(np.float32(s) * ratio)), e.max_holdout) for s in sizes]
    return len(sizes), float(np.mean([s - h for s, h in zip(sizes, hold, strict=True)]))


def _row_fit_steps(cfg: MBPOConfig, row: dict) -> list[float]:
    """A result row's fit minibatch steps per timed epoch: recorded, or from the schedule."""
    if "fit_steps" in row:
        return row["fit_steps"]
    steps = []
    for j, epochs in enumerate(row["fit_epochs"]):
        fits, rows = schedule_num_train(cfg, j)
        record = {"model/epochs": epochs, "model/fits": [fits], "model/num_train": [rows]}
        steps.append(fit_steps(record, cfg.ensemble.batch_size) if fits else None)
    return steps


def combine(paths: list[str]) -> dict:
    """Least-squares split of every timed epoch in `paths` (profile_epoch result files).

    Model: epoch_s = fixed[row] + c[fit] * fit_steps, with one fixed part per result row and
    one cost per fit minibatch step for each fit program: rows with the same `XLA_FLAGS`,
    seed count, ensemble configuration, `compact_fits` and `compact_widths` share it (with
    `compact_fits` a step is a loop step at whatever width its phase runs, so its cost is an
    average). A row without a recorded `compact_fits` ran before it was the default, so
    without it unless its overrides say otherwise. Epochs without a fit are left out.

    Returns:
        {"rows": [{"label", "epochs", "fixed_s", "fit"}], "ms_per_fit_step": {fit: ms},
        "mean_abs_residual_s"}, a fit named by its XLA_FLAGS, seeds and `ensemble.`
        overrides.

    Raises:
        ValueError: a file that is not JSON or holds no result rows, or too few epochs to
            separate the parts.
    """
    labels, row_fit, design, times = [], [], [], []
    for path in paths:
        try:
            with open(path) as f:
                results = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e
        rows = results.get("rows") if isinstance(results, dict) else None
        if not rows:
            raise ValueError(f"{path}: no profile_epoch result rows")
        meta = results["meta"]
        for row in rows:
            # how the seeds' fits ran, as recorded; a row without the record was written
            # before compact fits were the default, so ran without them unless told to
            base = dataclasses.replace(
                preset(meta["args"]["preset"]),
                compact_fits=row.get("compact_fits", False),
                compact_widths=row.get("compact_widths", "halving"),
            )
            cfg = override(base, row["overrides"])
            labels.append(f"{path}: S={row['seeds']} {' '.join(row['overrides'])}".strip())
            ens = [o for o in row["overrides"] if o.startswith("ensemble.")]
            if cfg.compact_fits:  # named whether set or a default, as the program differs
                ens.append("compact_fits=true")
                if cfg.compact_widths != "halving":
                    ens.append(f"compact_widths={cfg.compact_widths}")
            fit = f"XLA_FLAGS='{meta.get('xla_flags', '')}' S={row['seeds']} {' '.join(ens)}"
            # the ensemble config and the seeds' fits decide the program; the name labels it
            row_fit.append((fit.strip(), repr(cfg.ensemble)))
            for t, steps in zip(row["epoch_s_all"], _row_fit_steps(cfg, row), strict=True):
                if steps is not None:
                    design.append((len(labels) - 1, steps))
                    times.append(t)
    fits = sorted(set(row_fit))
    n, unknowns = len(labels), len(labels) + len(fits)
    if len(times) < unknowns + 1:
        raise ValueError(
            f"{len(times)} epochs with a fit for {n} rows and {len(fits)} fit programs: "
            f"need at least {unknowns + 1}"
        )
    a = np.zeros((len(times), unknowns))
    for i, (r, steps) in enumerate(design):
        a[i, r], a[i, n + fits.index(row_fit[r])] = 1.0, steps
    coef, *_ = np.linalg.lstsq(a, np.asarray(times), rcond=None)
    counts = np.bincount([r for r, _ in design], minlength=n)
    return {
        "rows": [
            {"label": lab, "epochs": int(c), "fixed_s": float(f), "fit": fit[0]}
            for lab, c, f, fit in zip(labels, counts, coef[:n], row_fit, strict=True)
        ],
        "ms_per_fit_step": {fit[0]: 1e3 * float(c) for fit, c in zip(fits, coef[n:], strict=True)},
        "mean_abs_residual_s": float(np.mean(np.abs(a @ coef - np.asarray(times)))),
    }


def floors(algo: MBPO, state) -> dict[str, float]:
    cfg = algo.config
    seeds = state.seeds
    n = algo.steps_per_call

    # physics only: the raw environment vmapped over seeds (and num_envs), n steps
    env = algo.env
    keys = jax.random.split(jax.random.PRNGKey(0), state.num_seeds * cfg.num_envs)
    env_state = jax.vmap(env.reset)(keys)
    actions = jnp.zeros((state.num_seeds * cfg.num_envs, env.action_size))

    @jax.jit
    def physics(s):
        return jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, actions), None), s, None, n)[0]

    # SAC updates only, on fixed pre-sampled batches
    batches = jax.vmap(algo.sac_batches)(
        seeds, jax.random.split(jax.random.PRNGKey(1), state.num_seeds)
    )

    @jax.jit
    def sac_only(sac_state, batches):
        def body(s, _):
            return jax.vmap(algo.sac.update_many)(s, batches, seeds.key)[0], None

        return jax.lax.scan(body, sac_state, None, n)[0]

    # ensemble forward passes only: k random-elite steps from D_env states, no policy or buffer
    learned = max(int(state.step) * cfg.num_envs - cfg.init_exploration_steps, 0)
    k = int(rollout_length(cfg.rollout_schedule, jnp.int32(learned // cfg.steps_per_epoch)))
    obs = seeds.env_buffer.data.obs[:, : cfg.rollout_batch_size]
    obs = jnp.broadcast_to(obs[:, :1], (state.num_seeds, cfg.rollout_batch_size, obs.shape[-1]))
    act = jnp.zeros((*obs.shape[:-1], env.action_size))

    @jax.jit
    def forward(model_state, obs):
        def body(o, key):
            step = lambda ms, o, a: algo.model.step(ms, o, a, key, mode="random_elite")[0]
            return jax.vmap(step)(model_state, o, act), None

        return jax.lax.scan(body, obs, jax.random.split(jax.random.PRNGKey(2), k))[0]

    return {
        "env": _time(physics, env_state),
        "sac": _time(sac_only, seeds.sac, batches),
        "rollout": _time(forward, seeds.model, obs),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="hopper")
    p.add_argument("--seeds", default="1,4,8,16", help="comma-separated seed counts")
    p.add_argument(
        "--epochs", type=int, default=2, help="learning epochs timed (2 or more: see '1st')"
    )
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument(
        "--no-split",
        action="store_true",
        help="time whole epochs only: skip the parts and floors, each a program of its own "
        "(on the card a compile of minutes), to compare configurations in one short call",
    )
    p.add_argument("--out")
    p.add_argument(
        "--combine",
        nargs="+",
        metavar="FILE",
        help="split the timed epochs of these result files (no profiling); see above",
    )
    args = p.parse_args(argv)
    if args.combine:
        try:
            split = combine(args.combine)
        except (OSError, ValueError) as e:
            p.error(str(e))
        print("| row | fit | epochs | fixed s (epoch without its fits) |\n|---|---|---:|---:|")
        for r in split["rows"]:
            print(f"| {r['label']} | {r['fit']} | {r['epochs']} | {r['fixed_s']:.2f} |")
        for fit, ms in split["ms_per_fit_step"].items():
            print(f"cost per fit minibatch step, {fit}: {ms:.3f} ms")
        print(f"mean abs residual {split['mean_abs_residual_s']:.3f} s")
        return [split]
    rows = []
    for num_seeds in [int(s) for s in args.seeds.split(",")]:
        cfg = override(preset(args.preset), args.overrides)
        needed = cfg.init_exploration_steps + (args.epochs + 1) * cfg.steps_per_epoch
        cfg = dataclasses.replace(cfg, total_steps=max(cfg.total_steps, needed)).validate()
        algo = MBPO(cfg)
        t0 = time.perf_counter()
        state = algo.init(num_seeds)
        fn = jax.jit(algo._train_epoch, donate_argnums=0).lower(state).compile()
        compile_s = time.perf_counter() - t0
        explore_epochs = -(-cfg.init_exploration_steps // cfg.steps_per_epoch)
        for _ in range(explore_epochs):
            state, _ = fn(state)
        epoch_s, fit_epochs, num_train, steps = [], [], [], []
        for _ in range(args.epochs):
            t = time.perf_counter()
            state, m = fn(state)
            jax.block_until_ready(m)
            epoch_s.append(time.perf_counter() - t)
            # per seed, the mean over the epoch's fits: under the seed vmap each fit's while
            # loop runs its slowest seed's epochs, so a spread across seeds is paid for in idle
            # seeds
            record = {k: jax.device_get(m[k]).tolist() for k in _FIT_KEYS}
            fit_epochs.append(record["model/epochs"])
            num_train.append(record["model/num_train"])
            steps.append(fit_steps(record, cfg.ensemble.batch_size))
        split = floor_epoch = None
        if not args.no_split:
            split = algo.epoch_time_split(algo.profile_components(state))
            floor = floors(algo, state)
            floor_epoch = {
                "env": floor["env"],
                "sac": floor["sac"],
                "rollout": floor["rollout"] * cfg.fits_per_epoch,
            }
        row = {
            "preset": args.preset,
            "overrides": args.overrides,
            "seeds": num_seeds,
            "device": str(jax.devices()[0].device_kind),
            "compile_s": compile_s,
            "epoch_s": min(epoch_s),
            "epoch_s_all": epoch_s,
            "fit_epochs": fit_epochs,
            "num_train": num_train,
            "fit_steps": steps,
            # how the seeds' fits ran, recorded since the default became compact (session BI)
            "compact_fits": cfg.compact_fits,
            "compact_widths": cfg.compact_widths,
            "split_s": split,
            "floor_s": floor_epoch,
            "peak_gib": peak_memory_gib(),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.out:  # as rows arrive: a capped device call keeps the seed counts it finished
            write_results(args.out, rows, args)
        del state, fn, algo
    # "epoch s" is the fastest timed epoch, "1st" the first learning epoch: its fits start
    # from an untrained ensemble and run longer, so it alone overstates the epoch
    # "fit ep": the largest per-seed mean of fit epochs in the last timed epoch
    cols = ["S", "epoch s", "1st", "env", "(floor)", "fit", "fit ep", "rollout", "(floor)"]
    cols += ["sac", "(floor)"]
    print("\n" + " ".join(f"{c:>8}" for c in [*cols, "GB"]))
    not_run = collections.defaultdict(lambda: float("nan"))  # a --no-split row's parts, floors
    for r in rows:
        s, f = r["split_s"] or not_run, r["floor_s"] or not_run
        vals = [r["epoch_s"], r["epoch_s_all"][0], s["env"], f["env"], s["model_fit"]]
        vals += [max(r["fit_epochs"][-1]), s["rollout"], f["rollout"]]
        vals += [s["sac"], f["sac"], r["peak_gib"] or 0.0]
        print(f"{r['seeds']:>8} " + " ".join(f"{v:8.2f}" for v in vals))
    return rows


if __name__ == "__main__":
    main()
