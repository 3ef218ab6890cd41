"""Paper 004's comparison at CPU scale: MBPO against model-free SAC on the OHOB patience cube.

Paper 004 (Fig. 4) finds MBPO reaching the cube's capture faster, in environment steps, than
SAC. Here both learn side by side with the same SAC networks and hyperparameters, the same
seeds and the same random initial steps, and each is tested after every epoch with the same
evaluation program (`MBPO.evaluate_policy`: deterministic policy, `--eval-episodes` episodes
per seed from the same starts). A test episode captures the ball when it ends before the
time limit (the cube terminates on capture only). SAC runs at one update per transition
(Haarnoja et al.) and, as a control for MBPO's update count, at MBPO's `num_sac_updates`:

    python3 benchmarks/cube_mbpo_vs_sac.py --seeds 0 1 2 --steps 10000 --out cube.json

MBPO runs the `ohob_cube` preset shrunk for a 2-core CPU (`CPU_SETTINGS`, each overridable by
`--set`); it is not the paper's model size, and the figures are a small-scale check of the
claim, not a reproduction of the figure. `--full` runs the preset as it is (7 members of
4x200, 100k rollouts, 20 SAC updates per step, SAC at 1 and 20): the card's comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import numpy as np

# the cube preset at CPU scale: the quick start's model and rollout sizes, 10 SAC updates a step
CPU_SETTINGS = (
    "steps_per_epoch=500",
    "init_exploration_steps=1000",
    "model_train_freq=250",
    "rollout_batch_size=5000",
    "num_sac_updates=10",
    "rollout_schedule=[1, 10, 1, 5]",
    "ensemble.num_members=5",
    "ensemble.num_elites=3",
    "ensemble.hidden_sizes=[64, 64]",
    "ensemble.max_epochs=20",
    "ensemble.weight_decays=None",  # after hidden_sizes, whose depth the preset's decays fit
    "sac.hidden_sizes=[128, 128]",
)


def mbpo_config(steps: int, eval_episodes: int, overrides: list[str], full: bool = False):
    """The cube preset at CPU scale, or as it is with `full` (the card's comparison)."""
    from mbpo_jax.config import override, preset

    cfg = override(preset("ohob_cube"), [*(() if full else CPU_SETTINGS), *overrides])
    return dataclasses.replace(cfg, total_steps=steps, eval_episodes=eval_episodes).validate()


def _row(algo: str, env_steps: int, episodes, limit: int, seconds: float) -> dict:
    returns, lengths = np.asarray(episodes.returns), np.asarray(episodes.lengths)
    return {
        "algo": algo,
        "env_steps": int(env_steps),
        "return_mean": returns.mean(axis=1).tolist(),  # per seed
        "capture_rate": (lengths < limit).mean(axis=1).tolist(),
        # over each seed's captured episodes only; None for a seed that captured none
        "steps_to_capture": [
            float(n[n < limit].mean()) if np.any(n < limit) else None for n in lengths
        ],
        "seconds": seconds,
    }


def run(args: argparse.Namespace) -> list[dict]:
    import envs
    from mbpo_jax.agents import SACAgent, SACAgentConfig
    from mbpo_jax.mbpo import MBPO

    cfg = mbpo_config(args.steps, args.eval_episodes, args.set, args.full)
    sizes = () if args.full else CPU_SETTINGS
    algo = MBPO(cfg)
    limit = cfg.episode_length
    epochs = cfg.total_steps // cfg.steps_per_epoch
    rows: list[dict] = []

    def emit(row):
        rows.append(row)
        cap = np.mean(row["capture_rate"])
        ret = np.mean(row["return_mean"])
        print(
            f"{row['algo']:>8}  steps {row['env_steps']:6d}  return {ret:8.1f}  "
            f"captured {cap:5.2f}  ({row['seconds']:.1f}s)",
            flush=True,
        )
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"settings": vars(args), "cpu_settings": sizes, "rows": rows}, f)

    eval_key = jax.random.PRNGKey(args.eval_seed)
    t0 = time.perf_counter()
    state = algo.init(args.seeds) if not args.no_mbpo else None
    for epoch in range(0 if args.no_mbpo else epochs):
        state, _ = algo.train_epoch(state)
        steps = (epoch + 1) * cfg.steps_per_epoch
        if steps > cfg.init_exploration_steps:
            episodes = jax.device_get(algo.evaluate_policy(state.seeds.sac.policy_params, eval_key))
            emit(_row("mbpo", steps, episodes, limit, time.perf_counter() - t0))

    env = envs.make("ohob_cube", physics=cfg.physics)
    keys = jax.vmap(jax.random.PRNGKey)(np.asarray(args.seeds))
    for updates in args.sac_updates:
        agent = SACAgent(
            SACAgentConfig(
                replay_capacity=cfg.total_steps,
                steps_per_epoch=cfg.steps_per_epoch,
                updates_per_step=updates,
                warmup_steps=cfg.init_exploration_steps,
                episode_length=limit,
                sac=cfg.sac,
            ).validate(),
            env,
        )
        t0 = time.perf_counter()
        states = jax.jit(jax.vmap(agent.init))(keys)
        train = jax.jit(jax.vmap(agent.train_epoch))
        for epoch in range(epochs - cfg.init_exploration_steps // cfg.steps_per_epoch):
            states, _ = train(states)
            steps = cfg.init_exploration_steps + (epoch + 1) * cfg.steps_per_epoch
            episodes = jax.device_get(algo.evaluate_policy(states.sac.policy_params, eval_key))
            emit(_row(f"sac_{updates}", steps, episodes, limit, time.perf_counter() - t0))
    return rows


def plot(rows: list[dict], path: str) -> None:
    """Capture rate and return against environment steps: the seeds' mean and its spread."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for algo in dict.fromkeys(r["algo"] for r in rows):
        mine = [r for r in rows if r["algo"] == algo]
        x = [r["env_steps"] for r in mine]
        for ax, key in zip(axes, ("capture_rate", "return_mean"), strict=True):
            y = np.array([r[key] for r in mine])  # [evaluations, seeds]
            (line,) = ax.plot(x, y.mean(1), label=algo)
            ax.fill_between(x, y.min(1), y.max(1), color=line.get_color(), alpha=0.15)
    axes[0].set_ylabel("test episodes captured (mean; band: seeds' range)")
    axes[1].set_ylabel("test return (mean; band: seeds' range)")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("OHOB cube: MBPO against SAC (CPU scale)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=10_000, help="environment steps per seed")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--sac-updates", type=int, nargs="+", default=None, help="(1 and MBPO's)")
    p.add_argument("--set", action="append", default=[], help="MBPO override, FIELD=VALUE")
    p.add_argument("--full", action="store_true", help="the ohob_cube preset's own sizes")
    p.add_argument("--no-mbpo", action="store_true", help="only the SAC runs (a second call)")
    p.add_argument("--no-sac", action="store_true", help="only the MBPO run")
    p.add_argument("--out", help="write the rows as JSON here (after each evaluation)")
    p.add_argument("--plot", help="draw the curves of --out's rows (or this run's) here")
    p.add_argument("--plot-only", action="store_true", help="only redraw --plot from --out")
    p.add_argument(
        "--with",
        dest="extra",
        action="append",
        default=[],
        metavar="FILE=LABEL",
        help="with --plot-only: also draw FILE's MBPO rows, labelled LABEL",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.plot_only:
        with open(args.out) as f:
            rows = json.load(f)["rows"]
        for item in args.extra:
            path, label = item.split("=", 1)
            with open(path) as f:
                rows += [{**r, "algo": label} for r in json.load(f)["rows"] if r["algo"] == "mbpo"]
        plot(rows, args.plot)
        return 0
    if args.no_sac:
        args.sac_updates = []
    elif args.sac_updates is None:
        cfg = mbpo_config(args.steps, args.eval_episodes, args.set, args.full)
        args.sac_updates = [1, cfg.num_sac_updates]
    rows = run(args)
    if args.plot:
        plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
