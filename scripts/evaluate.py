"""`mbpo-eval`: test episodes of a trained run's policies, read from its checkpoint.

    mbpo-eval runs/hopper                         # 100 episodes per seed, the newest checkpoint
    mbpo-eval runs/hopper --step 50 --episodes 20 --out runs/hopper/eval_50.json
    mbpo-eval runs/hopper --html runs/hopper/seed0.html   # and one episode to watch
    mbpo-eval runs/hopper --model-horizon 10              # and the model's open-loop error

Paper 001 reports each point of its curves as 100 test episodes of the deterministic policy;
`mbpo-train` evaluates `eval_episodes` of them as it goes. This reads only the policy
parameters of every seed from a checkpoint (`checkpoint.restore_part`: not the replay buffers)
and runs the same evaluation program, with its own key (`--eval-seed`), so the episodes are
new ones. `--html` records the first of those episodes for one seed and writes it as Brax's
HTML viewer (`envs.render`); its return is printed beside the evaluation's for that episode,
which it equals. `--model-horizon H` also reads each seed's ensemble and D_env and reports the
model's h-step error on real segments of D_env, h = 1..H, beside the no-change prediction's
(`mbpo_jax/model_error.py`); D_env's rows include the model's training data, so with
`--model-rows N` only the newest N rows are used (those since the last fit were never fit).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mbpo-eval", description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="run directory written by mbpo-train")
    p.add_argument("--episodes", type=int, default=100, help="test episodes per seed (100)")
    p.add_argument("--step", type=int, help="checkpoint (epoch) to read (default: newest)")
    p.add_argument("--eval-seed", type=int, default=0, help="key of the episodes (0)")
    p.add_argument("--out", help="write the per-episode results as JSON here")
    p.add_argument("--html", help="write one episode of --html-seed as an HTML replay here")
    p.add_argument("--html-seed", type=int, help="which of the run's seeds (default: first)")
    p.add_argument("--overwrite", action="store_true", help="replace existing --out/--html")
    m = p.add_argument_group("the model's open-loop error on D_env (mbpo_jax/model_error.py)")
    m.add_argument("--model-horizon", type=int, default=0, help="steps H (default 0: off)")
    m.add_argument("--model-rows", type=int, help="only the newest N rows of D_env (all)")
    m.add_argument("--model-segments", type=int, default=1000, help="segments per seed (1000)")
    m.add_argument("--model-mode", default="mean", help="DynamicsEnsemble.step mode (mean)")
    return p


def main(argv: list[str] | None = None) -> int:
    from scripts import run_cli

    return run_cli("mbpo-eval", build_parser(), run, argv)


def summarize(returns: np.ndarray, lengths: np.ndarray, seeds: list[int]) -> dict:
    """Per seed and across seeds, from [S, N] returns and lengths. The across-seed figure is
    the mean and standard deviation of the seeds' mean returns, as the papers plot it."""
    per_seed = [
        {
            "seed": seed,
            "return_mean": float(np.mean(returns[i])),
            "return_std": float(np.std(returns[i])),
            "length_mean": float(np.mean(lengths[i])),
            "returns": [float(r) for r in returns[i]],
            "lengths": [int(n) for n in lengths[i]],
        }
        for i, seed in enumerate(seeds)
    ]
    means = np.array([s["return_mean"] for s in per_seed])
    return {
        "return_mean": float(means.mean()),
        "return_std": float(means.std()),
        "per_seed": per_seed,
    }


def _check_writable(path: str | None, overwrite: bool, flag: str) -> None:
    if path is None:
        return
    if os.path.exists(path) and not overwrite:
        raise ValueError(f"{flag} {path} exists; pass --overwrite to replace it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ValueError(f"{flag} {path}: directory {parent} does not exist")


def run(args: argparse.Namespace) -> int:
    import envs
    from envs import render
    from mbpo_jax import checkpoint
    from mbpo_jax.evaluation import record_episode
    from mbpo_jax.mbpo import MBPO
    from scripts.train import read_run, warn_cpu_large_batch

    config, seeds = read_run(args.run)
    if args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    config = dataclasses.replace(config, eval_episodes=args.episodes).validate()
    _check_writable(args.out, args.overwrite, "--out")
    _check_writable(args.html, args.overwrite, "--html")
    algo = MBPO(config)
    html_index = None
    if args.html:
        if not isinstance(algo.env, envs.MjxEnv):
            raise ValueError(f"--html: {config.env} has no MuJoCo model to draw")
        html_seed = seeds[0] if args.html_seed is None else args.html_seed
        if html_seed not in seeds:
            raise ValueError(f"--html-seed {html_seed} is not one of the run's seeds {seeds}")
        html_index = seeds.index(html_seed)
    elif args.html_seed is not None:
        raise ValueError("--html-seed needs --html")
    _check_model_args(args)
    warn_cpu_large_batch(config, len(seeds), prog="mbpo-eval")

    template = jax.eval_shape(lambda: algo.init(seeds))
    ckpt_dir = os.path.join(args.run, "checkpoints")
    step, params = checkpoint.restore_part(
        ckpt_dir, template, lambda s: s.seeds.sac.policy_params, args.step
    )
    env_steps = step * config.steps_per_epoch
    print(
        f"mbpo-eval: {args.run}: {config.env}, checkpoint {step} ({env_steps} env steps), "
        f"{len(seeds)} seed(s) x {args.episodes} episodes on {jax.devices()[0]}",
        flush=True,
    )
    key = jax.random.PRNGKey(args.eval_seed)
    t0 = time.perf_counter()
    episodes = jax.device_get(algo.evaluate_policy(params, key))
    seconds = time.perf_counter() - t0
    returns, lengths = np.asarray(episodes.returns), np.asarray(episodes.lengths)
    result = {
        "run": args.run,
        "env": config.env,
        "checkpoint_epoch": step,
        "env_steps": env_steps,
        "episodes": args.episodes,
        "eval_seed": args.eval_seed,
        "seconds": seconds,
        **summarize(returns, lengths, seeds),
    }
    for s in result["per_seed"]:
        print(
            f"  seed {s['seed']:>3}  return {s['return_mean']:9.1f} +- {s['return_std']:7.1f}"
            f"  length {s['length_mean']:6.1f}"
        )
    print(
        f"mbpo-eval: return {result['return_mean']:.1f} +- {result['return_std']:.1f} across "
        f"{len(seeds)} seed(s) ({seconds:.1f}s with the compile)"
    )

    if html_index is not None:
        one = jax.tree.map(lambda x: x[html_index], params)
        # the evaluation's first episode of this seed: its reset key and the shared act key
        reset_key = jax.random.split(key, len(seeds) * args.episodes)[html_index * args.episodes]

        def policy(obs, k):
            return algo.sac.act(one, obs, k, True)

        record = jax.jit(
            lambda: record_episode(algo.env, policy, reset_key, key, config.episode_length)
        )
        trajectory = jax.device_get(record())
        n = int(trajectory.length)
        page = render.episode_html(algo.env.mj_model, trajectory.qpos[: n + 1], algo.env.dt)
        with open(args.html, "w") as f:
            f.write(page)
        recorded = float(np.sum(trajectory.rewards))
        result["html"] = {
            "path": args.html,
            "seed": seeds[html_index],
            "return": recorded,
            "length": n,
        }
        print(
            f"mbpo-eval: seed {seeds[html_index]}'s first episode ({n} steps, return "
            f"{recorded:.1f}; the evaluation's {returns[html_index, 0]:.1f}) in {args.html}"
        )
    if args.model_horizon:
        _, (models, buffers) = checkpoint.restore_part(
            ckpt_dir, template, lambda s: (s.seeds.model, s.seeds.env_buffer), step
        )
        result["model_error"] = model_errors(algo, models, buffers, seeds, args, key)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


def _check_model_args(args: argparse.Namespace) -> None:
    from mbpo_jax.dynamics import STEP_MODES

    if args.model_horizon < 0:
        raise ValueError(f"--model-horizon must be >= 0, got {args.model_horizon}")
    if args.model_segments <= 0:
        raise ValueError(f"--model-segments must be positive, got {args.model_segments}")
    if args.model_rows is not None and args.model_rows <= 0:
        raise ValueError(f"--model-rows must be positive, got {args.model_rows}")
    modes = [m for m in STEP_MODES if m != "member"]  # "member" needs an index per row
    if args.model_mode not in modes:
        raise ValueError(f"--model-mode {args.model_mode!r} unknown; valid: {modes}")


def model_errors(algo, models, buffers, seeds: list[int], args, key: jax.Array) -> dict:
    """Each seed's open-loop model error over D_env's segments (`mbpo_jax.model_error`): the
    same number of segments per seed, drawn at random, so one program serves every seed."""
    from mbpo_jax import model_error

    horizon, num_envs = args.model_horizon, algo.config.num_envs
    cut = []
    for i in range(len(seeds)):
        rows = model_error.chronological(jax.tree.map(lambda x, i=i: x[i], buffers))
        last = args.model_rows
        segs, _ = model_error.segments(rows, num_envs, horizon, last)
        # one scale for every window: the variance of all of D_env, the data the model fit
        cut.append((segs, np.var(rows.obs, axis=0)))
    count = min(args.model_segments, *(len(segs.obs) for segs, _ in cut))
    if count == 0:
        raise ValueError(
            f"--model-horizon {horizon}: some seed's D_env holds no {horizon} consecutive steps"
            f"{'' if args.model_rows is None else f' in its newest {args.model_rows} rows'}"
        )
    step = functools.partial(algo.model.step, mode=args.model_mode)
    rng = np.random.default_rng(args.eval_seed)
    per_seed = []
    for i, (segs, var) in enumerate(cut):
        pick = np.sort(rng.choice(len(segs.obs), count, replace=False))
        segs = model_error.Segments(*(x[pick] for x in segs))
        state = jax.tree.map(lambda x, i=i: x[i], models)
        err = model_error.open_loop_errors(step, state, segs, var, jax.random.fold_in(key, i))
        per_seed.append({"seed": seeds[i], **{k: v.tolist() for k, v in err._asdict().items()}})
    mean = {k: np.mean([s[k] for s in per_seed], axis=0).tolist() for k in ("model", "no_change")}
    out = {
        "horizon": horizon,
        "mode": args.model_mode,
        "rows": args.model_rows,
        "segments_per_seed": count,
        "per_seed": per_seed,
        **{f"{k}_mean": v for k, v in mean.items()},
    }
    shown = range(horizon) if horizon <= 10 else sorted({0, 1, 4, 9, horizon - 1})
    print(
        f"mbpo-eval: the model's open-loop error ({args.model_mode}), {count} segments of "
        f"{horizon} real steps per seed, normalised by D_env's variance (no-change in brackets):"
    )
    print(
        "  "
        + "  ".join(
            f"h={h + 1}: {mean['model'][h]:.3g} ({mean['no_change'][h]:.3g})" for h in shown
        )
    )
    return out


if __name__ == "__main__":
    sys.exit(main())
