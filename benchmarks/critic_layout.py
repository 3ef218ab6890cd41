"""The twin critics as one 2-member batched MLP (the project's `TwinQ`) or as two plain MLPs.

The project evaluates both critics as one `EnsembleMLP` with stacked parameters: the first
layer is one [in, 2 * hidden] matmul over the shared input, the later layers batched matmuls
over the member axis. Brax's SAC runs two separate MLPs. On the 2-core CPU the project's whole
update was at times 5-20% slower than Brax's (RESULTS.md), and the batched matmuls were the
suspect. This benchmark times the critic alone: forward and backward of the sum of both
critics' Q values with respect to their parameters, over one batch, as a `lax.scan` of
`--steps` gradient steps, the layouts alternating over `--repeats` rounds (median).

    python benchmarks/critic_layout.py                               # batch 256, 2x256
    python benchmarks/critic_layout.py --batch 16 --hidden 16 16 --steps 4 --repeats 1  # quick
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

from mbpo_jax.logger import write_results
from mbpo_jax.networks import MLP, TwinQ

LAYOUTS = ("batched", "separate")


def critic_fns(layout: str, hidden: tuple[int, ...], obs: int, act: int, key: jax.Array):
    """(params, q_fn) with q_fn(params, obs [B, O], act [B, A]) -> [2, B] Q values."""
    o, a = jnp.zeros((1, obs)), jnp.zeros((1, act))
    if layout == "batched":
        twin = TwinQ(hidden)
        return twin.init(key, o, a)["params"], lambda p, o, a: twin.apply({"params": p}, o, a)
    mlp = MLP(hidden, 1)
    keys = jax.random.split(key, 2)
    x = jnp.concatenate([o, a], -1)
    params = [mlp.init(k, x)["params"] for k in keys]

    def q_fn(p, o, a):
        x = jnp.concatenate([o, a], -1)
        # two members, written out: the layout Brax uses (two networks, no member axis)
        return jnp.stack(
            [mlp.apply({"params": p[0]}, x)[:, 0], mlp.apply({"params": p[1]}, x)[:, 0]]
        )

    return params, q_fn


def measure(a: argparse.Namespace) -> list[dict]:
    """Microseconds per forward-and-backward step of each layout."""
    k_obs, k_act, k_net = jax.random.split(jax.random.PRNGKey(a.seed), 3)
    obs = jax.random.normal(k_obs, (a.batch, a.obs))
    act = jax.random.uniform(k_act, (a.batch, a.act), minval=-1.0, maxval=1.0)
    runs = {}
    for layout in LAYOUTS:
        params, q_fn = critic_fns(layout, tuple(a.hidden), a.obs, a.act, k_net)

        def steps(p, q_fn=q_fn):
            def body(p, _):
                g = jax.grad(lambda p: jnp.sum(q_fn(p, obs, act)))(p)
                return jax.tree.map(lambda x, y: x - 1e-6 * y, p, g), None

            return jax.lax.scan(body, p, None, length=a.steps)[0]

        fn = jax.jit(steps)
        jax.block_until_ready(fn(params))  # compile
        runs[layout] = (fn, params, [])
    for _ in range(a.repeats):
        for fn, params, times in runs.values():
            t = time.perf_counter()
            jax.block_until_ready(fn(params))
            times.append(time.perf_counter() - t)
    device = str(jax.devices()[0].platform)
    return [
        {
            "layout": layout,
            "us_per_step": statistics.median(times) / a.steps * 1e6,
            "times_s": times,
            "device": device,
        }
        for layout, (_, _, times) in runs.items()
    ]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--obs", type=int, default=11)
    p.add_argument("--act", type=int, default=3)
    p.add_argument("--steps", type=int, default=200, help="gradient steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rows = measure(a)
    base = rows[0]["us_per_step"]
    print(f"twin critics, batch {a.batch}, hidden {a.hidden}, obs {a.obs}, act {a.act}")
    for r in rows:
        print(f"  {r['layout']:<9} {r['us_per_step']:9.1f} us/step  {r['us_per_step'] / base:.2f}x")
    if a.out:
        write_results(a.out, rows, a)
    return rows


if __name__ == "__main__":
    main()
