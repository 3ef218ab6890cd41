"""Model-free SAC: the project's agent vs `brax.training.agents.sac.train`, same budget.

Both get the same environment (`envs.make(--env)`), the same number of environment steps, the
same parallel environments, prefill, batch, learning rate, discount, tau, reward scale, network
sizes and gradient updates per vectorised env step. Reported for each: the learning curve
(deterministic eval return, `--eval-episodes` episodes, vs env steps) and gradient updates per
second measured over the training epochs after the first (the first includes compilation).

Known differences, kept on purpose (each side as its authors wrote it):
* Brax's target entropy is -0.5|A|; the project's is set to the same here (`--target-entropy
  -0.5*A` by default) to match.
* Brax prefills the buffer with its initial policy, the project with uniform random actions.
* Brax masks time-limit transitions out of the critic loss; the project bootstraps them from the
  true final observation.
* Both use `envs.wrap_for_training` (resampling auto-reset) via Brax's `wrap_env_fn`.

    python benchmarks/sac_vs_brax.py --env hopper --num-timesteps 1000000 --num-envs 128 \\
        --updates-per-step 32 --epochs 20 --out sac_vs_brax.json
    python benchmarks/sac_vs_brax.py --env point_mass --num-timesteps 4000 --num-envs 4 \\
        --episode-length 20 --hidden 32 32 --epochs 2 --prefill 200     # tiny CPU check
"""

from __future__ import annotations

import argparse
import functools
import math
import time

import jax
import numpy as np

import envs
from mbpo_jax import brax_compat
from mbpo_jax.agents import SACAgent, SACAgentConfig
from mbpo_jax.logger import write_results
from mbpo_jax.sac import SACConfig


def run_project(a, env) -> dict:
    steps = epoch_steps(a)
    sac_cfg = SACConfig(
        hidden_sizes=tuple(a.hidden),
        batch_size=a.batch,
        learning_rate=a.lr,
        discount=a.discount,
        tau=a.tau,
        reward_scale=a.reward_scale,
        target_entropy=a.target_entropy_scale * env.action_size,
        passes=a.passes,
    )
    cfg = SACAgentConfig(
        num_envs=a.num_envs,
        replay_capacity=a.num_timesteps,
        steps_per_epoch=steps,
        updates_per_step=a.updates_per_step,
        warmup_steps=math.ceil(a.prefill / a.num_envs),
        episode_length=a.episode_length,
        eval_episodes=a.eval_episodes,
        sac=sac_cfg,
    )
    agent = SACAgent(cfg, env)
    t0 = time.perf_counter()
    state = jax.block_until_ready(agent.init(jax.random.PRNGKey(a.seed)))
    eval_key = jax.random.PRNGKey(a.seed + 1)
    curve = [(int(state.env_steps), float(agent.evaluate(state, eval_key)["return"]))]
    epoch_times = []
    for e in range(a.epochs):
        t = time.perf_counter()
        state, metrics = agent.train_epoch(state)
        jax.block_until_ready(metrics)
        epoch_times.append(time.perf_counter() - t)
        r = float(agent.evaluate(state, jax.random.fold_in(eval_key, e))["return"])
        curve.append((int(state.env_steps), r))
        print(f"  project  steps={curve[-1][0]:9d}  eval={r:10.2f}", flush=True)
    updates_per_epoch = steps * a.updates_per_step
    timed = epoch_times[1:] or epoch_times
    return {
        "curve": curve,
        "grad_updates_per_s": updates_per_epoch * len(timed) / sum(timed),
        "env_steps_per_s": steps * a.num_envs * len(timed) / sum(timed),
        "wall_s": time.perf_counter() - t0,
        "first_epoch_s": epoch_times[0],
    }


def run_brax(a, env) -> dict:
    brax_compat.patch_jax()
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

    curve, sps = [], []

    def progress(step, metrics):
        if "eval/episode_reward" in metrics:
            curve.append((int(step), float(metrics["eval/episode_reward"])))
            print(f"  brax     steps={step:9d}  eval={curve[-1][1]:10.2f}", flush=True)
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    t0 = time.perf_counter()
    sac_train.train(
        environment=env,
        num_timesteps=a.num_timesteps,
        episode_length=a.episode_length,
        wrap_env_fn=lambda e, episode_length, **_: envs.wrap_for_training(e, episode_length),
        num_envs=a.num_envs,
        num_eval_envs=a.eval_episodes,
        learning_rate=a.lr,
        discounting=a.discount,
        seed=a.seed,
        batch_size=a.batch,
        num_evals=a.epochs + 1,
        reward_scaling=a.reward_scale,
        tau=a.tau,
        min_replay_size=a.prefill,
        max_replay_size=a.num_timesteps,
        grad_updates_per_step=a.updates_per_step,
        deterministic_eval=True,
        network_factory=functools.partial(
            sac_networks.make_sac_networks, hidden_layer_sizes=tuple(a.hidden)
        ),
        progress_fn=progress,
    )
    timed = sps[1:] or sps  # the first epoch's sps includes compilation
    env_sps = float(np.mean(timed)) if timed else float("nan")
    return {
        "curve": curve,
        # each actor step is num_envs env steps followed by updates_per_step updates
        "grad_updates_per_s": env_sps * a.updates_per_step / a.num_envs,
        "env_steps_per_s": env_sps,
        "wall_s": time.perf_counter() - t0,
    }


def epoch_steps(a) -> int:
    """Vectorised env steps per epoch, computed as brax's train computes them."""
    prefill = math.ceil(a.prefill / a.num_envs) * a.num_envs
    return math.ceil((a.num_timesteps - prefill) / (max(a.epochs, 1) * a.num_envs))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--physics", default=None, help="envs option physics= (faithful | fast)")
    p.add_argument("--num-timesteps", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--epochs", type=int, default=20, help="train/eval rounds (brax num_evals-1)")
    p.add_argument("--prefill", type=int, default=8192, help="transitions before learning")
    p.add_argument("--updates-per-step", type=int, default=32)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--discount", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--reward-scale", type=float, default=1.0)
    p.add_argument("--target-entropy-scale", type=float, default=-0.5, help="x |A| (brax: -0.5)")
    p.add_argument("--passes", default="grouped", help="the project's SACConfig.passes")
    p.add_argument("--eval-episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", choices=["project", "brax"], default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    opts = {} if a.physics is None else {"physics": a.physics}
    env = envs.make(a.env, **opts)

    dev = jax.devices()[0]
    print(
        f"SAC on {a.env}: {a.num_timesteps} env steps, {a.num_envs} envs, "
        f"{a.updates_per_step} updates/step, batch {a.batch}, hidden {a.hidden}; "
        f"{dev.platform} {getattr(dev, 'device_kind', '')}"
    )
    header = (
        f"{'agent':8s} {'final eval':>11s} {'best eval':>10s} {'updates/s':>10s} "
        f"{'env steps/s':>12s} {'wall s':>8s}"
    )
    results = {}
    for name, run in (("project", run_project), ("brax", run_brax)):
        if a.only not in (None, name):
            continue
        results[name] = run(a, env)
        # each agent's line and the JSON as soon as it finishes, so a time cap that stops the
        # second agent keeps the first one's figures
        print(header + "\n" + _summary(name, results[name]), flush=True)
        if a.out:
            write_results(a.out, results, a)
    print("\n" + header)
    for name, r in results.items():
        print(_summary(name, r))


def _summary(name: str, r: dict) -> str:
    rets = [c[1] for c in r["curve"]] or [float("nan")]
    return (
        f"{name:8s} {rets[-1]:11.2f} {max(rets):10.2f} {r['grad_updates_per_s']:10.0f} "
        f"{r['env_steps_per_s']:12.0f} {r['wall_s']:8.1f}"
    )


if __name__ == "__main__":
    main()
