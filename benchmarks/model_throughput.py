"""Dynamics-ensemble throughput: model transitions/s and train steps/s.

Model transitions: S start states rolled out H steps (default 100k x 15, MBPO's hopper rollouts
at the end of the schedule) with `step(mode="random_elite")`, actions uniform in [-1, 1], one
`lax.scan` over the horizon in one jit. Train steps: `model_fit.sgd_step` of all M members on one
minibatch each (the inner step of `fit`), `lax.scan` over K steps. Timings exclude compilation
(one warm-up call), median of --repeats calls.

    python benchmarks/model_throughput.py                       # paper sizes (GPU)
    python benchmarks/model_throughput.py --starts 2000 --train-steps 20 \\
        --ensembles 7x4x200 16x4x512 32x4x200 --out /tmp/model.json   # CPU
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig
from mbpo_jax.logger import write_results
from mbpo_jax.model_fit import sgd_step


def _parse_ensemble(spec: str) -> tuple[int, int, int]:
    """'MxLxW' -> (members, layers, width)."""
    try:
        m, layers, w = (int(v) for v in spec.split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"ensemble {spec!r} is not MxLxW, e.g. 7x4x200") from e
    return m, layers, w


def _time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench(
    members: int,
    layers: int,
    width: int,
    *,
    obs_size: int,
    action_size: int,
    num_elites: int,
    starts: int,
    horizon: int,
    train_steps: int,
    batch_size: int,
    repeats: int,
) -> dict:
    """Times one ensemble size; returns a result row."""
    cfg = EnsembleConfig(
        num_members=members,
        num_elites=min(num_elites, members),
        hidden_sizes=(width,) * layers,
        weight_decays=None,
        batch_size=batch_size,
    )
    model = DynamicsEnsemble(cfg, obs_size, action_size)
    key = jax.random.PRNGKey(0)
    state = jax.jit(model.init)(key)

    @jax.jit
    def rollout(state, obs, key):
        def body(obs, k):
            k_act, k_model = jax.random.split(k)
            act = jax.random.uniform(k_act, (starts, action_size), minval=-1.0, maxval=1.0)
            next_obs, reward = model.step(state, obs, act, k_model, mode="random_elite")
            return next_obs, jnp.sum(reward)

        return jax.lax.scan(body, obs, jax.random.split(key, horizon))

    obs0 = jax.random.normal(key, (starts, obs_size))
    t_roll = _time(lambda: rollout(state, obs0, key), repeats)

    x = jax.random.normal(key, (train_steps, members, batch_size, model.input_size))
    y = jax.random.normal(key, (train_steps, members, batch_size, model.target_size))
    weights = jnp.ones((batch_size,))
    active = jnp.ones((members,), bool)

    @jax.jit
    def train(params, opt_state):
        def body(carry, xy):
            params, opt_state = carry
            params, opt_state, loss = sgd_step(model, params, opt_state, active, *xy, weights)
            return (params, opt_state), jnp.mean(loss)

        return jax.lax.scan(body, (params, opt_state), (x, y))

    t_train = _time(lambda: train(state.params, state.opt_state), repeats)
    return {
        "ensemble": f"{members}x({layers}x{width})",
        "members": members,
        "elites": cfg.num_elites,
        "layers": layers,
        "width": width,
        "starts": starts,
        "horizon": horizon,
        "rollout_s": t_roll,
        "transitions_per_s": starts * horizon / t_roll,
        "train_steps": train_steps,
        "batch_size": batch_size,
        "train_s": t_train,
        "train_steps_per_s": train_steps / t_train,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--ensembles",
        nargs="+",
        type=_parse_ensemble,
        default=[(7, 4, 200), (16, 4, 512), (32, 4, 200)],
        help="MxLxW: members x hidden layers x width (default 7x4x200 16x4x512 32x4x200)",
    )
    p.add_argument("--elites", type=int, default=5, help="elites used by random_elite sampling")
    p.add_argument("--obs-size", type=int, default=11, help="O (hopper: 11)")
    p.add_argument("--action-size", type=int, default=3, help="A (hopper: 3)")
    p.add_argument("--starts", type=int, default=100_000, help="rollout start states S")
    p.add_argument("--horizon", type=int, default=15, help="rollout length H")
    p.add_argument("--train-steps", type=int, default=200, help="minibatch steps per timing")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=str, default=None, help="write results as JSON here")
    args = p.parse_args(argv)

    rows = [
        bench(
            m,
            layers,
            w,
            obs_size=args.obs_size,
            action_size=args.action_size,
            num_elites=args.elites,
            starts=args.starts,
            horizon=args.horizon,
            train_steps=args.train_steps,
            batch_size=args.batch_size,
            repeats=args.repeats,
        )
        for m, layers, w in args.ensembles
    ]
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; O={args.obs_size} A={args.action_size}")
    header = f"{'ensemble':>14} {'S x H':>12} {'transitions/s':>14} {'train steps/s':>14}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['ensemble']:>14} {r['starts']:>7} x {r['horizon']:<3} "
            f"{r['transitions_per_s']:>14.4g} {r['train_steps_per_s']:>14.4g}"
        )
    if args.out:
        write_results(args.out, rows, args)
    return rows


if __name__ == "__main__":
    main()
