"""The project's SAC update inside the model-free agent's loop against the same update alone.

Inside the loop, the update time is (step at `--updates` updates - step at 1 update) /
(`--updates` - 1), a step being one `SACAgent.train_epoch` step: one vectorised env step,
then the updates. The env is the point mass, whose step costs the same whatever the policy
does. On Hopper the `while` Newton solver's cost depends on the visited states, which would
leak into the difference. Alone, `SAC.update_many` runs over as many random batches, with its
metrics dropped (as `sac_update.py` times it) and kept (as the loop keeps them). The
variants alternate over `--repeats` rounds, and each figure is the median.

    python benchmarks/sac_inloop.py                       # 2x256 networks, batch 256
    python benchmarks/sac_inloop.py --hidden 32 32 --batch 32 --steps 4 --repeats 2  # quick
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

import envs
from mbpo_jax.agents import SACAgent, SACAgentConfig
from mbpo_jax.logger import write_results
from mbpo_jax.sac import SAC, SACConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_update import make_batches  # the same random batches as sac_update.py


def _timed(fn, *args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def measure(a: argparse.Namespace) -> dict:
    """Per-update milliseconds: in the loop, alone with metrics dropped, alone with them kept."""
    env = envs.make("point_mass")
    obs, act = env.observation_size, env.action_size
    sac_cfg = SACConfig(hidden_sizes=tuple(a.hidden), batch_size=a.batch)
    epochs = {}  # updates per step -> (agent, state) for the jitted train_epoch
    for g in (a.updates, 1):
        cfg = SACAgentConfig(
            num_envs=a.num_envs,
            replay_capacity=a.capacity,
            steps_per_epoch=a.steps,
            updates_per_step=g,
            warmup_steps=max(1, -(-a.batch // a.num_envs)),
            episode_length=100,
            eval_episodes=1,
            sac=sac_cfg,
        ).validate()
        agent = SACAgent(cfg, env)
        state = agent.init(jax.random.PRNGKey(a.seed))
        state, metrics = agent.train_epoch(state)  # compiles
        jax.block_until_ready(metrics)
        epochs[g] = (agent, state)
    sac = SAC(sac_cfg, obs, act)
    n = a.updates * a.steps
    batches = make_batches(jax.random.PRNGKey(a.seed + 1), n, a.batch, obs, act)
    sac_state = jax.jit(sac.init)(jax.random.PRNGKey(a.seed))
    key = jax.random.PRNGKey(a.seed + 2)
    alone = {
        "dropped": jax.jit(lambda s, b, k: sac.update_many(s, b, k)[0]),
        "kept": jax.jit(sac.update_many),
    }
    for fn in alone.values():
        jax.block_until_ready(fn(sac_state, batches, key))  # compiles
    times = {"loop_many": [], "loop_one": [], "dropped": [], "kept": []}
    for _ in range(a.repeats):
        for g, name in ((a.updates, "loop_many"), (1, "loop_one")):
            agent, state = epochs[g]
            times[name].append(_timed(agent.train_epoch, state) / a.steps)
        for name, fn in alone.items():
            times[name].append(_timed(fn, sac_state, batches, key) / n)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    return {
        "step_ms_at_updates": med["loop_many"],
        "step_ms_at_1": med["loop_one"],
        "in_loop_update_ms": (med["loop_many"] - med["loop_one"]) / (a.updates - 1),
        "alone_update_ms_metrics_dropped": med["dropped"],
        "alone_update_ms_metrics_kept": med["kept"],
        "device": str(jax.devices()[0]),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--updates", type=int, default=16, help="updates per step (the many)")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=40, help="vectorised steps per timed epoch")
    p.add_argument("--capacity", type=int, default=20_000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.updates < 2:
        p.error(f"--updates must be at least 2 (the difference to 1 update), got {a.updates}")
    r = measure(a)
    print(
        f"step at {a.updates} updates {r['step_ms_at_updates']:.3f} ms, at 1 "
        f"{r['step_ms_at_1']:.3f} ms: in the loop {r['in_loop_update_ms']:.3f} ms/update; "
        f"alone {r['alone_update_ms_metrics_dropped']:.3f} (metrics dropped) / "
        f"{r['alone_update_ms_metrics_kept']:.3f} ms/update (kept); {r['device']}"
    )
    if a.out:
        write_results(a.out, [r], a)
    return r


if __name__ == "__main__":
    main()
