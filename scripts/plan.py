"""`mbpo-plan` (or `python -m scripts.plan`): MBRL with model-predictive control (random
shooting, PETS, PDDM, POPLIN); writes config.json and metrics.jsonl (one record per epoch,
MBPO's keys).

    python -m scripts.plan --algo pets --env ohob_cube --out runs/pets_cube --seeds 0 1 2
    python -m scripts.plan --algo random_shooting --env point_mass --epochs 3 --episode-length 20 \
        --init-episodes 2 --set horizon=5 --set population=64 --members 3 --hidden 32 32
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
import time

import jax
import numpy as np

from mbpo_jax import planners
from mbpo_jax.logger import JsonlWriter


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mbpo-plan", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--algo", default="pets", choices=planners.names())
    p.add_argument("--env", default="ohob_cube")
    p.add_argument("--env-option", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--out", required=True, help="run directory (config.json, metrics.jsonl)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--epochs", type=int, default=50)
    p.add_argument("--episode-length", type=int, default=200)
    p.add_argument("--init-episodes", type=int, default=5)
    p.add_argument("--episodes-per-epoch", type=int, default=1)
    p.add_argument("--propagation", default="ts1", choices=planners.PROPAGATIONS)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="planner config override, e.g. --set population=200 --set horizon=10",
    )
    p.add_argument("--members", type=int, default=7, help="ensemble members")
    p.add_argument("--elites", type=int, default=5)
    p.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200])
    p.add_argument("--model-epochs", type=int, default=200, help="cap on epochs per model fit")
    p.add_argument("--true-dynamics", action="store_true", help="plan on exact dynamics (toys)")
    return p


def _pairs(items: list[str]) -> tuple[tuple[str, object], ...]:
    out = []
    for item in items:
        if "=" not in item:
            raise ValueError(f"expected NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out.append((k.strip(), _value(v)))
    return tuple(out)


def build_config(args: argparse.Namespace):
    from mbpo_jax.dynamics import EnsembleConfig
    from mbpo_jax.planners.agent import AgentConfig

    ensemble = EnsembleConfig(
        num_members=args.members,
        num_elites=min(args.elites, args.members),
        hidden_sizes=tuple(args.hidden),
        weight_decays=None,
        learn_reward=False,
        max_epochs=args.model_epochs,
    )
    return AgentConfig(
        env=args.env,
        env_options=_pairs(args.env_option),
        planner=args.algo,
        planner_options=_pairs(args.set),
        propagation=args.propagation,
        episode_length=args.episode_length,
        init_episodes=args.init_episodes,
        episodes_per_epoch=args.episodes_per_epoch,
        epochs=args.epochs,
        true_dynamics=args.true_dynamics,
        ensemble=ensemble,
    ).validate()


def main(argv: list[str] | None = None) -> int:
    from scripts import run_cli

    return run_cli("mbpo-plan", build_parser(), run, argv)


def run(args: argparse.Namespace) -> int:
    import json

    from mbpo_jax.planners.agent import MBRLAgent

    if os.path.exists(os.path.join(args.out, "metrics.jsonl")):
        raise ValueError(f"{args.out} already holds a run; choose another --out")
    config = build_config(args)
    agent = MBRLAgent(config)
    # the environment and the planner are built (and their options checked) before any file
    planner_config = {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(agent.planner.config).items()
    }
    agent.env  # noqa: B018
    os.makedirs(args.out, exist_ok=True)
    record = config.to_dict()
    record["planner_config"] = planner_config
    record["run"] = {"seeds": args.seeds, "algo": args.algo, "device": str(jax.devices()[0])}
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(record, f, indent=2, sort_keys=True, default=str)

    t0 = time.perf_counter()
    state = agent.init(args.seeds)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    with JsonlWriter(os.path.join(args.out, "metrics.jsonl")) as writer:
        for epoch in range(config.epochs):
            t = time.perf_counter()
            state, metrics = agent.train_epoch(state)
            metrics = jax.device_get(metrics)
            epoch_s = time.perf_counter() - t
            steps = config.episodes_per_epoch * config.episode_length
            rec = {
                "epoch": epoch,
                "env_steps": int(np.max(metrics.pop("env_steps"))),
                "time/epoch": epoch_s,
                "time/env_steps_per_s": steps * len(args.seeds) / epoch_s,
                **metrics,
            }
            if epoch == 0:
                rec["time/compile"] = epoch_s
                rec["time/init"] = init_s
            writer.write(rec)
            ret = float(np.mean(metrics["eval/return_mean"]))
            print(
                f"epoch {epoch:4d}  steps {rec['env_steps']}  return {ret:9.2f}  "
                f"{rec['time/env_steps_per_s']:8.1f} steps/s  {epoch_s:.2f}s/epoch",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
