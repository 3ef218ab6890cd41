"""`mbpo-train`: run MBPO (or resume a run) and write config.json, metrics.jsonl, checkpoints.

    mbpo-train --env hopper --seeds 4 --total-steps 125000 --out runs/hopper
    mbpo-train --preset hopper-cpu-quick --out runs/quick --set sac.learning_rate=1e-3
    mbpo-train --resume runs/hopper --total-steps 200000

Host work (evaluation, logging, checkpoints, the progress bar) happens between the compiled
epochs only.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from typing import TYPE_CHECKING

import jax
import numpy as np

if TYPE_CHECKING:
    from mbpo_jax.config import MBPOConfig


def parse_seeds(text: str) -> list[int]:
    """'4' -> [0, 1, 2, 3]; '3,7' -> [3, 7]; '5,' -> [5] (seed 5 alone)."""
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s.strip()]
        else:
            n = int(text)
            if n <= 0:
                hint = " (for seed 0 alone write --seeds 1 or --seeds 0,)" if n == 0 else ""
                raise argparse.ArgumentTypeError(
                    f"--seeds: {text!r} asks for {n} seeds; need at least one{hint}"
                )
            seeds = list(range(n))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds: expected N or a,b,c, got {text!r}") from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"--seeds: no seed in {text!r}")
    if min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds: seeds are non-negative, got {min(seeds)}")
    if len(set(seeds)) != len(seeds):
        # two copies of one seed are the same run twice, vmapped
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        raise argparse.ArgumentTypeError(f"--seeds: seed(s) {twice} given more than once")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mbpo-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", help="environment (default: the preset's)")
    p.add_argument("--preset", help="configuration preset (default: the env's name)")
    p.add_argument(
        "--seeds",
        type=parse_seeds,
        default=[0],
        help="N (seeds 0..N-1) or a,b,c; one seed s alone as 's,' (default 1)",
    )
    p.add_argument("--total-steps", type=int, help="environment steps per seed")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. num_sac_updates=10 or ensemble.num_members=5",
    )
    p.add_argument("--out", help="run directory (config.json, metrics.jsonl, checkpoints/)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR")
    p.add_argument("--checkpoint-every", type=int, default=10, help="epochs (0: only at end)")
    p.add_argument(
        "--profile-every", type=int, default=0, help="epochs between time-split profiles (0: off)"
    )
    p.add_argument("--eval-seed", type=int, default=12345)
    p.add_argument("--no-progress", action="store_true", help="plain log lines, no bar")
    p.add_argument("--tensorboard", action="store_true", help="also log scalars to OUT/tensorboard")
    return p


def main(argv: list[str] | None = None) -> int:
    from scripts import run_cli

    return run_cli("mbpo-train", build_parser(), run, argv)


def _resolve_config(args):
    from mbpo_jax.config import PRESETS, override, preset

    if args.resume:
        config, seeds = read_run(args.resume)
        saved = config
        if args.env or args.preset or args.overrides:
            raise ValueError(
                "--resume takes the saved configuration; only --total-steps may change"
            )
        out = args.resume
    else:
        if args.env and not args.preset:
            import envs

            if args.env not in envs.names():
                raise ValueError(f"unknown environment {args.env!r}; valid: {envs.names()}")
        name = args.preset or (args.env if args.env in PRESETS else "hopper")
        config = preset(name)
        if args.env:
            config = dataclasses.replace(config, env=args.env)
        config = override(config, args.overrides)
        seeds = args.seeds
        out = args.out
        saved = None
    if args.total_steps is not None:
        config = dataclasses.replace(config, total_steps=args.total_steps)
    return config.validate(), saved, seeds, out


def write_run_config(out: str, config: MBPOConfig, seeds: list[int]) -> None:
    """Write `out/config.json` as `--resume` reads it: the config and the run's seeds, with
    the library versions it ran on (returns move with a MuJoCo or XLA release)."""
    from mbpo_jax import checkpoint
    from mbpo_jax.logger import library_versions

    run_info = {"seeds": seeds, "versions": library_versions()}
    checkpoint.write_config(out, {**config.to_dict(), "run": run_info})


def read_run(run_dir: str) -> tuple[MBPOConfig, list[int]]:
    """The configuration and seeds of the run in `run_dir`, from its config.json."""
    from mbpo_jax import checkpoint
    from mbpo_jax.config import MBPOConfig

    saved = checkpoint.read_config(run_dir)
    run_info = saved.pop("run", {})
    return MBPOConfig.from_dict(saved), run_info.get("seeds", [0])


def warn_cpu_large_batch(config: MBPOConfig, num_seeds: int, prog: str = "mbpo-train") -> None:
    # the jaxlib 0.10.x CPU hang (envs.CPU_LARGE_BATCH); the flag that avoids it slows small
    # batches, so it is the user's choice, said here
    import envs

    batch = num_seeds * max(config.num_envs, config.eval_episodes)
    flag = envs.CPU_LARGE_BATCH_FLAG
    if (
        batch > envs.CPU_LARGE_BATCH
        and jax.default_backend() == "cpu"
        and flag not in os.environ.get("XLA_FLAGS", "")
    ):
        print(
            f"{prog}: warning: {batch} environments step together (seeds x eval episodes) "
            f"on the CPU, where jaxlib 0.10.x can hang above {envs.CPU_LARGE_BATCH}; if it "
            f"stalls, rerun with XLA_FLAGS={flag}",
            file=sys.stderr,
        )


def run(args) -> int:
    from mbpo_jax import checkpoint, replay
    from mbpo_jax.logger import JsonlWriter, TensorBoardWriter, peak_memory_gib
    from mbpo_jax.mbpo import MBPO, commit

    config, saved, seeds, out = _resolve_config(args)
    if out is None:
        raise ValueError("--out DIR is required (or --resume DIR)")
    warn_cpu_large_batch(config, len(seeds))
    algo = MBPO(config)
    num_epochs = math.ceil(config.total_steps / config.steps_per_epoch)
    ckpt_dir = os.path.join(out, "checkpoints")

    t0 = time.perf_counter()
    # this line comes before the compile (minutes on a CPU): benchmarks/gpu_run.sh reads the
    # physics from it to stop a mistaken run early
    print(
        f"mbpo-train: {config.env} ({config.physics} physics), {len(seeds)} seed(s), "
        f"{num_epochs} epochs of {config.steps_per_epoch} steps on {jax.devices()[0]}",
        flush=True,
    )
    if args.resume:
        # restore with the saved shapes (abstract: nothing of init compiles), then grow D_env
        # if the run was extended
        template = jax.eval_shape(lambda: MBPO(saved).init(seeds))
        start_epoch, state = checkpoint.restore(ckpt_dir, template)
        if start_epoch >= num_epochs:
            print(f"run in {out} already has {start_epoch} epochs; raise --total-steps to extend")
            return 0
        capacity = config.env_buffer_capacity
        grown = jax.vmap(lambda b: replay.grow(b, capacity))(state.seeds.env_buffer)
        state = commit(state.replace(seeds=state.seeds.replace(env_buffer=grown)))
        if config != saved:
            write_run_config(out, config, seeds)
        jax.block_until_ready(state)
        init_s = time.perf_counter() - t0
        # the epoch and evaluation programs compile side by side before the first epoch, so
        # every epoch's time/epoch is the steady-state time
        compile_s = algo.compile(state)
    else:
        start_epoch = 0
        if os.path.exists(os.path.join(out, "metrics.jsonl")):
            raise ValueError(f"{out} already holds a run; use --resume {out} or another --out")
        # init's program compiles beside the epoch's and the evaluation's, before the state
        # exists: it is most of what init costs (on the H100, 13.1 s of init with it in session
        # V, 0.5 s without it in session W)
        compile_s = algo.compile(seeds=seeds)
        t_init = time.perf_counter()
        state = jax.block_until_ready(algo.init(seeds))
        init_s = time.perf_counter() - t_init
        write_run_config(out, config, seeds)
    print(
        f"mbpo-train: compiled the epoch and the evaluation in {compile_s:.1f}s"
        f"{'' if args.resume else ' (with init)'}; init {init_s:.1f}s",
        flush=True,
    )

    writer = JsonlWriter(os.path.join(out, "metrics.jsonl"), append=bool(args.resume))
    board = TensorBoardWriter(os.path.join(out, "tensorboard"), seeds) if args.tensorboard else None
    progress = _Progress(num_epochs, start_epoch, disable=args.no_progress)
    split = None
    try:
        for epoch in range(start_epoch, num_epochs):
            t_epoch = time.perf_counter()
            state, metrics = algo.train_epoch(state)
            metrics = jax.device_get(metrics)
            epoch_s = time.perf_counter() - t_epoch
            record = {
                "epoch": epoch + 1,
                "env_steps": (epoch + 1) * config.steps_per_epoch,
                "time/epoch": epoch_s,
                **metrics,
            }
            if epoch == start_epoch:
                record["time/compile"] = compile_s
                record["time/init"] = init_s
            if (epoch + 1) % config.eval_every == 0 or epoch + 1 == num_epochs:
                t_eval = time.perf_counter()
                key = jax.random.fold_in(jax.random.PRNGKey(args.eval_seed), epoch + 1)
                episodes = jax.device_get(algo.evaluate(state, key))
                record["eval/return_mean"] = episodes.returns.mean(axis=1)
                record["eval/return_std"] = episodes.returns.std(axis=1)
                record["eval/length_mean"] = episodes.lengths.mean(axis=1)
                record["time/eval"] = time.perf_counter() - t_eval
            if args.profile_every and (epoch + 1 - start_epoch) % args.profile_every == 0:
                # one timed call per phase after its warm-up: the phases take seconds on the
                # card, and every extra repeat of the env phase is a whole epoch of physics
                split = algo.epoch_time_split(algo.profile_components(state, repeats=1))
            if split is not None:
                record.update({f"time/split/{k}": v for k, v in split.items()})
            peak = peak_memory_gib()
            if peak is not None:
                record["memory/peak_gib"] = peak
            writer.write(record)
            if board is not None:
                board.write(record)
            progress.update(record, config.steps_per_epoch * len(seeds) / epoch_s)
            done = epoch + 1 == num_epochs
            if done or (args.checkpoint_every and (epoch + 1) % args.checkpoint_every == 0):
                checkpoint.save(ckpt_dir, epoch + 1, state)
    finally:
        progress.close()
        writer.close()
        if board is not None:
            board.close()
    total = time.perf_counter() - t0
    print(f"mbpo-train: done in {total:.1f}s; outputs in {out}")
    return 0


class _Progress:
    """A rich progress bar with the latest eval return and throughput, or plain lines."""

    def __init__(self, total: int, start: int, disable: bool):
        self._bar = None
        self._ret = float("nan")
        if not disable and sys.stdout.isatty():
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self._bar = Progress(
                TextColumn("epoch"),
                MofNCompleteColumn(),
                BarColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
            )
            self._task = self._bar.add_task("mbpo", total=total, completed=start, info="")
            self._bar.start()

    def update(self, record: dict, steps_per_s: float) -> None:
        if "eval/return_mean" in record:
            self._ret = float(np.mean(record["eval/return_mean"]))
        info = (
            f"steps {record['env_steps']}  return {self._ret:8.1f}  "
            f"{steps_per_s:7.0f} steps/s  {record['time/epoch']:.2f}s/epoch"
        )
        if self._bar is not None:
            self._bar.update(self._task, advance=1, info=info)
        else:
            print(f"epoch {record['epoch']:4d}  {info}", flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


if __name__ == "__main__":
    sys.exit(main())
