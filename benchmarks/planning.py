"""Planning throughput: MPC control steps per second of each planner on a given environment.

Each planner plans `--steps` consecutive control steps (one `lax.scan`, warm start carried) on
the environment's exact dynamics (`--model true`, toy envs) or on a freshly initialised
ensemble (`--model ensemble`: the same FLOPs as a trained one), `--seeds` vmapped in parallel.

    python -m benchmarks.planning --env point_mass --model true --horizon 5 --population 64
    python -m benchmarks.planning --env ohob_cube --planners pets pddm --out bench.json
"""

from __future__ import annotations

import argparse
import ast
import time

import jax

import envs
from mbpo_jax import planners
from mbpo_jax.logger import write_results


def _overrides(name: str, args) -> dict:
    kw = {"horizon": args.horizon, "population": args.population}
    if name != "random_shooting":
        kw["num_particles"] = args.particles
    if name in ("pets",) or name.startswith("poplin"):
        kw.update(num_elites=max(1, args.population // 10), iterations=args.iterations)
    if name == "pddm":
        kw["iterations"] = 1
    if name.startswith("poplin"):
        kw["hidden"] = tuple(args.policy_hidden)
    return kw


def bench(name: str, args) -> dict:
    options = {k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in args.env_option)}
    env = envs.make(args.env, **options)
    o, a = env.observation_size, env.action_size
    if args.model == "true":
        model, params = planners.true_model(env), None
    else:
        from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig

        ens = DynamicsEnsemble(
            EnsembleConfig(
                num_members=args.members,
                num_elites=min(5, args.members),
                hidden_sizes=tuple(args.hidden),
                weight_decays=None,
                learn_reward=False,
            ),
            o,
            a,
        )
        model = planners.ensemble_model(ens, env.reward_fn, env.termination_fn, args.propagation)
        params = jax.vmap(ens.init)(jax.random.split(jax.random.PRNGKey(0), args.seeds))
    planner = planners.make(name, model, o, a, **_overrides(name, args))

    def run(params, key):
        k0, k1 = jax.random.split(key)
        obs = env.reset(k0).obs
        st = planner.init(k0, o)

        def body(st, k):
            act, st, _info = planner.plan(st, params, obs, k)
            return st, act

        return jax.lax.scan(body, st, jax.random.split(k1, args.steps))[1]

    keys = jax.random.split(jax.random.PRNGKey(1), args.seeds)
    in_axes = (None if params is None else 0, 0)
    f = jax.jit(jax.vmap(run, in_axes=in_axes))
    t = time.perf_counter()
    jax.block_until_ready(f(params, keys))
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(f(params, jax.random.split(jax.random.PRNGKey(2), args.seeds)))
    run_s = time.perf_counter() - t
    return {
        "planner": name,
        "env": args.env,
        "model": args.model,
        "seeds": args.seeds,
        "steps": args.steps,
        "plan_steps_per_s": args.steps * args.seeds / run_s,
        "compile_s": compile_s,
        "config": {k: str(v) for k, v in vars(planner.config).items()},
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="point_mass")
    p.add_argument("--env-option", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--planners", nargs="+", default=planners.names())
    p.add_argument("--model", choices=("true", "ensemble"), default="ensemble")
    p.add_argument("--propagation", default="ts1", choices=planners.PROPAGATIONS)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--population", type=int, default=500)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--members", type=int, default=7)
    p.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200])
    p.add_argument("--policy-hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--steps", type=int, default=20, help="control steps timed per seed")
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args(argv)
    rows = [bench(name, args) for name in args.planners]
    print(f"{'planner':18s} {'steps/s':>10s} {'compile s':>10s}   ({jax.devices()[0]})")
    for r in rows:
        print(f"{r['planner']:18s} {r['plan_steps_per_s']:10.1f} {r['compile_s']:10.1f}")
    if args.out:
        write_results(args.out, rows, args)


if __name__ == "__main__":
    main()
