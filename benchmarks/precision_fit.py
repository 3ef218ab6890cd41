"""What bfloat16 products do to the dynamics fit: per-output error and learned variance.

Session BC's 4-seed Hopper runs (benchmarks/RESULTS.md) ended with the bfloat16 ensemble's
training loss 0.21-0.35 above float32's at the same holdout MSE, and more of its model rollouts
terminating. One explanation: the products' rounding sets a floor under the error, hence the
variance, that the ensemble reaches on its most predictable outputs, which the mean-squared
error (dominated by the least predictable ones) does not show. This probe fits the MBPO Hopper
ensemble on the same real Hopper transitions once per `matmul_dtype`, from the same key, and
reports for each output (the 11 observation deltas and the reward), on transitions it never
saw: the elites' mean-squared error and their mean predicted log-variance, both in the fit's
normalised target space, with the fit's own metrics.

The transitions come from `--num-envs` environments of the preset (Hopper by default: MJX,
the preset's physics, episodes auto-reset) under uniform random actions: not a learned
policy's states, but the same outputs to predict.

    python benchmarks/precision_fit.py --rows 20000 --out /tmp/precision_fit.json
    python benchmarks/precision_fit.py --rows 2000 --max-epochs 3   # a quick check
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

import envs
from mbpo_jax import normalizer, replay
from mbpo_jax.config import preset
from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig
from mbpo_jax.logger import write_results
from mbpo_jax.mbpo import MBPO
from mbpo_jax.precision import MATMUL_DTYPES
from mbpo_jax.types import Transition


def collect(key: jax.Array, rows: int, num_envs: int, env: Env) -> Transition:
    """`rows` transitions [rows, ...] of `env` (unbatched, from `envs.make`) under uniform
    random actions, `num_envs` at a time with auto-reset. `next_obs` is the observation the
    step reached, before any reset; `terminal` marks terminations, not time limits."""
    env = envs.wrap_for_training(env)
    steps = -(-rows // num_envs)
    reset_key, act_key = jax.random.split(key)
    # jitted: an MJX reset run op by op costs tens of seconds on a CPU
    state = jax.jit(env.reset)(jax.random.split(reset_key, num_envs))

    def step(state, k):
        action = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
        nstate = env.step(state, action)
        terminal = nstate.done * (1.0 - nstate.info["truncation"])
        t = Transition(state.obs, action, nstate.reward, nstate.info["final_obs"], terminal)
        return nstate, t

    _, data = jax.jit(lambda s, ks: jax.lax.scan(step, s, ks))(
        state, jax.random.split(act_key, steps)
    )
    return jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:]))[:rows], data)


def per_output(model: DynamicsEnsemble, state, test: Transition) -> tuple[np.ndarray, ...]:
    """The elites' mean-squared error and mean predicted log-variance per output [T], both in
    the fit's normalised target space, over the rows of `test`."""
    mean, logvar = model.predict(state, test.obs, test.action)  # [M, N, T], raw units
    std = state.target_stats.std
    target = normalizer.normalize(
        state.target_stats, model.targets(test.obs, test.reward, test.next_obs)
    )
    elites = state.elites
    err = (normalizer.normalize(state.target_stats, mean[elites]) - target) ** 2
    norm_logvar = logvar[elites] - 2.0 * jnp.log(std)
    return np.asarray(err.mean(axis=(0, 1))), np.asarray(norm_logvar.mean(axis=(0, 1)))


def fit(config: EnsembleConfig, data: Transition, key: jax.Array):
    """The ensemble of `config` fitted on all of `data` from `key`, as MBPO fits D_env.

    Returns:
        (model, fitted state, the fit's metrics, seconds with the compile).
    """
    model = DynamicsEnsemble(config, data.obs.shape[-1], data.action.shape[-1])
    example = jax.tree.map(lambda x: x[0], data)
    buffer = replay.insert(replay.init(example, data.obs.shape[0]), data)
    init_key, fit_key = jax.random.split(key)
    state = model.init(init_key)
    t0 = time.perf_counter()
    state, metrics = jax.block_until_ready(jax.jit(model.fit)(state, buffer, fit_key))
    return model, state, metrics, time.perf_counter() - t0


def fit_once(config: EnsembleConfig, data: Transition, test: Transition, key) -> dict:
    model, state, metrics, fit_s = fit(config, data, key)
    mse, logvar = per_output(model, state, test)
    return {
        "matmul": config.matmul_dtype,
        "fit_s_with_compile": fit_s,
        "epochs": int(metrics["epochs"]),
        "train_loss": float(metrics["train_loss"]),
        "holdout_mse": float(jnp.mean(state.holdout_mse[state.elites])),
        "test_mse_per_output": mse.tolist(),
        "test_logvar_per_output": logvar.tolist(),
        "test_mse": float(mse.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rows", type=int, default=20_000, help="training transitions")
    p.add_argument("--test-rows", type=int, default=5_000, help="unseen transitions to score")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--preset", default="hopper-vec50", help="ensemble config and physics")
    p.add_argument("--max-epochs", type=int, help="cap the fit's epochs (default: the preset's)")
    p.add_argument("--matmul", nargs="+", default=list(MATMUL_DTYPES), choices=MATMUL_DTYPES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON file for the rows")
    args = p.parse_args(argv)
    if args.rows < 100 or args.test_rows < 1:
        p.error("--rows must be at least 100 and --test-rows at least 1")
    try:
        base = preset(args.preset)
    except ValueError as e:  # an unknown name: one line naming the valid ones
        p.error(str(e))
    key = jax.random.PRNGKey(args.seed)
    data_key, test_key, fit_key = jax.random.split(key, 3)
    t0 = time.perf_counter()
    env = MBPO(base).env  # the preset's environment and physics, as training builds it
    data = collect(data_key, args.rows, args.num_envs, env)
    test = collect(test_key, args.test_rows, args.num_envs, env)
    print(
        f"precision_fit: {base.env}, {args.rows} + {args.test_rows} transitions in "
        f"{time.perf_counter() - t0:.1f}s"
    )
    rows = []
    for matmul in args.matmul:
        config = dataclasses.replace(base.ensemble, matmul_dtype=matmul)
        if args.max_epochs is not None:
            config = dataclasses.replace(config, max_epochs=args.max_epochs)
        config.validate()
        row = fit_once(config, data, test, fit_key)
        rows.append(row)
        print(
            f"precision_fit: {matmul}: {row['epochs']} epochs, train loss "
            f"{row['train_loss']:.3f}, holdout MSE {row['holdout_mse']:.5f}, unseen MSE "
            f"{row['test_mse']:.5f} ({row['fit_s_with_compile']:.1f}s with compile)"
        )
    names = [f"dobs{i}" for i in range(len(rows[0]["test_mse_per_output"]) - 1)] + ["reward"]
    print(
        "| output | " + " | ".join(f"{r['matmul']} MSE | {r['matmul']} logvar" for r in rows) + " |"
    )
    print("|---|" + "---:|---:|" * len(rows))
    for i, name in enumerate(names):
        cells = [
            f"{r['test_mse_per_output'][i]:.3g} | {r['test_logvar_per_output'][i]:.2f}"
            for r in rows
        ]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.out:
        write_results(args.out, rows, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
