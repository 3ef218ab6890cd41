"""SAC update latency: the project's fused update vs a hand-written floor vs Brax's SAC update.

What is measured: one jitted call runs `--updates` consecutive SAC gradient steps in a
`lax.scan` (critic, actor, temperature, Polyak targets) on batches already on the device, so
Python dispatch and data transfer are excluded; the time of a call divided by `--updates` is the
latency of one update (for N vmapped seeds: of one update of all N seeds). Compilation is
excluded (one warm-up call); the median over `--repeats` calls is reported.

Implementations, all the same math (tanh-Gaussian policy, twin critics with the minimum in the
target, entropy-regularised target, learned temperature, Adam, Polyak):

* `project`: `mbpo_jax.sac.SAC.update_many` (`SACConfig.passes="grouped"`, the default).
* `project_fused`: the same with `passes="fused"` (one policy pass, one 6-member critic pass).
* `project_flat`, `project_fused_flat`: those two with Adam over one flat parameter vector
  (`optax.flatten`), to see whether one optimiser kernel instead of one per leaf pays.
* `project_shared`: `project` with `SACConfig.critic_input="shared"` (the critics' shared
  input through one [in, 2 x hidden] first-layer product, transposed to member-major forward
  and backward), the default until session BF; the default broadcasts the input to both
  members and runs one batched product, which needs no transpose. Files written before that
  change name the shared layer `project` and the broadcast `project_bcast`.
* `project_bf16`: `project` with `SACConfig.matmul_dtype="bfloat16"` (bfloat16 products with
  float32 sums, `mbpo_jax.precision`).
* `floor`: written here with plain jnp matmuls and optax, no abstraction and no fusion tricks:
  lists of (W, b) per network, two separate critics, one backward pass through the sum of the
  three losses, one Adam.
* `brax`: Brax's own SAC pieces (`brax.training.agents.sac.networks.make_sac_networks`,
  `losses.make_losses`, `brax.training.gradients.gradient_update_fn`) composed into a step the
  way `brax.training.agents.sac.train` composes them (alpha, critic, actor updates from the
  parameters at the start of the step, then Polyak). Brax's `train` cannot time updates alone,
  so this isolates exactly its update math; replay sampling and env steps are not included in
  any of the three.

    python benchmarks/sac_update.py --updates 100 --repeats 5 --seeds 1 8 --out sac_update.json

`--interleave` compiles every implementation of a seed count before timing any, then
alternates their calls round by round: on a machine whose speed drifts (this project's 2-core
CPU moves by 10% between runs) a comparison of implementations then sees the drift alike.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import os
import re
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mbpo_jax.logger import write_results
from mbpo_jax.sac import SAC, SACConfig
from mbpo_jax.types import Transition

sys.path.insert(0, str(Path(__file__).resolve().parent))
import trace_summary  # a sibling script

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def make_batches(key, g: int, b: int, obs: int, act: int) -> Transition:
    k = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(k[0], (g, b, obs)),
        action=jax.random.uniform(k[1], (g, b, act), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (g, b)),
        next_obs=jax.random.normal(k[3], (g, b, obs)),
        terminal=(jax.random.uniform(k[4], (g, b)) < 0.05).astype(jnp.float32),
    )


# --- project ----------------------------------------------------------------------------------
class _FlatAdamSAC(SAC):
    """The project's SAC with its Adam over one flat vector (`optax.flatten`): the same
    elementwise arithmetic in one kernel instead of one per parameter leaf."""

    @property
    def optimiser(self) -> optax.GradientTransformation:
        return optax.flatten(optax.adam(self.config.learning_rate))


def project_impl(
    cfg: SACConfig,
    obs: int,
    act: int,
    passes: str = "grouped",
    flat=False,
    matmul="float32",
    critic_input=None,
):
    cfg = dataclasses.replace(
        cfg, passes=passes, matmul_dtype=matmul, critic_input=critic_input or cfg.critic_input
    )
    sac = (_FlatAdamSAC if flat else SAC)(cfg, obs, act)
    return sac.init, sac.update_many


# --- floor: plain jnp + optax -------------------------------------------------------------------
def floor_impl(cfg: SACConfig, obs: int, act: int):
    opt = optax.adam(cfg.learning_rate)
    te = -float(act) if cfg.target_entropy is None else cfg.target_entropy

    def init_mlp(key, sizes):
        keys = jax.random.split(key, len(sizes) - 1)
        return [
            (jax.random.normal(k, (i, o)) / np.sqrt(i), jnp.zeros(o))
            for k, i, o in zip(keys, sizes[:-1], sizes[1:], strict=True)
        ]

    def mlp(params, x):
        for w, b in params[:-1]:
            x = jax.nn.relu(x @ w + b)
        w, b = params[-1]
        return x @ w + b

    def pi(params, o, eps):
        mean, z = jnp.split(mlp(params, o), 2, axis=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(z) + 1)
        u = mean + jnp.exp(log_std) * eps
        logp = -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)
        logp = logp - 2 * (np.log(2) - u - jax.nn.softplus(-2 * u))
        return jnp.tanh(u), logp.sum(-1)

    def init(key):
        h = list(cfg.hidden_sizes)
        kp, k1, k2 = jax.random.split(key, 3)
        q = (init_mlp(k1, [obs + act, *h, 1]), init_mlp(k2, [obs + act, *h, 1]))
        tr = {"pi": init_mlp(kp, [obs, *h, 2 * act]), "q": q, "log_alpha": jnp.float32(0)}
        return tr, q, opt.init(tr)

    def loss(tr, tq, batch, key):
        sg = jax.lax.stop_gradient
        k1, k2 = jax.random.split(key)
        alpha = jnp.exp(tr["log_alpha"])
        a_n, logp_n = pi(tr["pi"], batch.next_obs, jax.random.normal(k1, batch.action.shape))
        x_n = jnp.concatenate([batch.next_obs, sg(a_n)], -1)
        v = jnp.minimum(mlp(tq[0], x_n), mlp(tq[1], x_n))[:, 0] - sg(alpha * logp_n)
        y = sg(cfg.reward_scale * batch.reward + cfg.discount * (1 - batch.terminal) * v)
        x = jnp.concatenate([batch.obs, batch.action], -1)
        critic = sum(0.5 * jnp.mean((mlp(q, x)[:, 0] - y) ** 2) for q in tr["q"])
        a, logp = pi(tr["pi"], batch.obs, jax.random.normal(k2, batch.action.shape))
        x_pi = jnp.concatenate([batch.obs, a], -1)
        q_pi = jnp.minimum(*(mlp(sg(q), x_pi) for q in tr["q"]))[:, 0]
        actor = jnp.mean(sg(alpha) * logp - q_pi)
        alpha_loss = -alpha * jnp.mean(sg(logp) + te)
        return critic + actor + alpha_loss

    def update_many(state, batches, key):
        def step(s, xs):
            tr, tq, os = s
            batch, k = xs
            g = jax.grad(loss)(tr, tq, batch, k)
            upd, os = opt.update(g, os, tr)
            tr = optax.apply_updates(tr, upd)
            tq = jax.tree.map(lambda t, p: t + cfg.tau * (p - t), tq, tr["q"])
            return (tr, tq, os), None

        n = batches.reward.shape[0]
        state, _ = jax.lax.scan(step, state, (batches, jax.random.split(key, n)))
        return state, {}

    return init, update_many


# --- brax ---------------------------------------------------------------------------------------
def brax_impl(cfg: SACConfig, obs: int, act: int):
    from brax.training import gradients
    from brax.training import types as btypes
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.sac import losses as sac_losses
    from brax.training.agents.sac import networks as sac_networks

    nets = sac_networks.make_sac_networks(obs, act, hidden_layer_sizes=cfg.hidden_sizes)
    alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
        nets, reward_scaling=cfg.reward_scale, discounting=cfg.discount, action_size=act
    )
    # as in brax's train: alpha Adam at 3e-4, policy and critic Adam at `learning_rate`
    opt_alpha = optax.adam(3e-4)
    opt_pi = optax.adam(cfg.learning_rate)
    opt_q = optax.adam(cfg.learning_rate)
    alpha_update = gradients.gradient_update_fn(alpha_loss, opt_alpha, pmap_axis_name=None)
    critic_update = gradients.gradient_update_fn(critic_loss, opt_q, pmap_axis_name=None)
    actor_update = gradients.gradient_update_fn(actor_loss, opt_pi, pmap_axis_name=None)
    norm = running_statistics.init_state(specs.Array((obs,), jnp.dtype("float32")))

    def init(key):
        kp, kq = jax.random.split(key)
        pp, qp, la = nets.policy_network.init(kp), nets.q_network.init(kq), jnp.float32(0)
        return (pp, qp, qp, la, opt_pi.init(pp), opt_q.init(qp), opt_alpha.init(la))

    def to_brax(b: Transition):
        return btypes.Transition(
            observation=b.obs,
            action=b.action,
            reward=b.reward,
            discount=1.0 - b.terminal,
            next_observation=b.next_obs,
            extras={"state_extras": {"truncation": jnp.zeros_like(b.reward)}, "policy_extras": {}},
        )

    def update_many(state, batches, key):
        def step(s, xs):
            pp, qp, tq, la, opp, oq, oa = s
            batch, k = xs
            t = to_brax(batch)
            ka, kc, kp = jax.random.split(k, 3)
            _, la_new, oa = alpha_update(la, pp, norm, t, ka, optimizer_state=oa)
            alpha = jnp.exp(la)
            _, qp_new, oq = critic_update(qp, pp, norm, tq, alpha, t, kc, optimizer_state=oq)
            _, pp_new, opp = actor_update(pp, norm, qp, alpha, t, kp, optimizer_state=opp)
            tq = jax.tree.map(lambda x, y: x * (1 - cfg.tau) + y * cfg.tau, tq, qp_new)
            return (pp_new, qp_new, tq, la_new, opp, oq, oa), None

        n = batches.reward.shape[0]
        state, _ = jax.lax.scan(step, state, (batches, jax.random.split(key, n)))
        return state, {}

    return init, update_many


IMPLS: dict[str, Callable] = {
    "project": project_impl,
    "project_fused": functools.partial(project_impl, passes="fused"),
    "project_flat": functools.partial(project_impl, flat=True),
    "project_fused_flat": functools.partial(project_impl, passes="fused", flat=True),
    "project_bf16": functools.partial(project_impl, matmul="bfloat16"),
    "project_shared": functools.partial(project_impl, critic_input="shared"),
    "floor": floor_impl,
    "brax": brax_impl,
}


_NOT_KERNELS = {
    "parameter",
    "constant",
    "get-tuple-element",
    "tuple",
    "bitcast",
    "while",
    "conditional",
    "call",
    "after-all",
    "partition-id",
    "replica-id",
}


# "%name = SHAPE op(": SHAPE is one array or a tuple such as "(f32[4]{0}, /*index=1*/s32[])",
# as a multi-output fusion or a while loop has
_INSTRUCTION = re.compile(r"= (?:\((?:[^()]|\([^()]*\))*\)|\S+) ([a-z][\w\-]*)\(")


def _instructions(compiled_text: str):
    """(computation, op kind) of every instruction of an HLO module's text."""
    current = None
    for line in compiled_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            current = head.group(1)
        elif line.startswith("}"):
            current = None
        elif current and (op := _INSTRUCTION.search(line)):
            yield current, op.group(1)


def kernels_by_computation(compiled_text: str) -> dict[str, collections.Counter]:
    """Launching operations of an optimised HLO module, by computation and op kind.

    Covers every computation that is not itself the body of a fusion or a reducer, leaving
    out instructions that launch nothing (parameters, tuples, bitcasts, control flow). On a
    GPU each counted instruction is one kernel or library call.
    """
    called = set(re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", compiled_text))
    counts: dict[str, collections.Counter] = {}
    for computation, op in _instructions(compiled_text):
        if computation not in called and op not in _NOT_KERNELS:
            counts.setdefault(computation, collections.Counter())[op] += 1
    return counts


def kernel_count(compiled_text: str) -> int:
    """Operations that launch work in an optimised HLO module (a proxy for GPU kernels): the
    total of `kernels_by_computation`."""
    return sum(sum(c.values()) for c in kernels_by_computation(compiled_text).values())


def innermost_loop_kernels(compiled_text: str) -> tuple[str, collections.Counter]:
    """The busiest while-loop body that runs no loop of its own, and its kernels by op kind:
    in a program of nested loops, the work of one trip of the innermost loop."""
    bodies = set(re.findall(r"body=%?([\w.\-]+)", compiled_text))
    with_loops = {c for c, op in _instructions(compiled_text) if op == "while"}
    counts = kernels_by_computation(compiled_text)
    inner = [b for b in bodies - with_loops if b in counts]
    if not inner:
        raise ValueError("no while-loop body launches any kernel")
    name = max(inner, key=lambda b: sum(counts[b].values()))
    return name, counts[name]


def compiled_update_stats(name, cfg, obs, act) -> dict:
    """Kernels (`kernel_count`) and XLA's FLOP estimate of one update, from one compile.

    The program is update_many over one batch (XLA inlines the 1-trip loop, so the cost
    analysis sees its body).
    """
    init, update_many = IMPLS[name](cfg, obs, act)
    key = jax.random.PRNGKey(0)
    batches = make_batches(key, 1, cfg.batch_size, obs, act)
    fn = jax.jit(lambda s, b, k: update_many(s, b, k)[0])
    compiled = fn.lower(jax.eval_shape(init, key), batches, key).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost  # a list in older jax
    return {"kernels": kernel_count(compiled.as_text()), "flops": float(cost.get("flops", 0.0))}


def prepare_impl(name, cfg, obs, act, seeds, updates) -> tuple[Callable[[], None], float]:
    """Compile `name`'s `updates`-step program for `seeds` vmapped seeds (a warm-up call).

    Returns:
        (call, compile_s): call() runs the program once more, to completion, carrying the
        donated state from one call to the next.
    """
    init, update_many = IMPLS[name](cfg, obs, act)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    batches = jax.vmap(lambda k: make_batches(k, updates, cfg.batch_size, obs, act))(keys)
    if seeds == 1:
        state = jax.jit(init)(keys[0])
        batches = jax.tree.map(lambda x: x[0], batches)
        fn = jax.jit(lambda s, b, k: update_many(s, b, k)[0], donate_argnums=0)
        key = keys[0]
    else:
        state = jax.jit(jax.vmap(init))(keys)
        fn = jax.jit(jax.vmap(lambda s, b, k: update_many(s, b, k)[0]), donate_argnums=0)
        key = keys
    carry = [state]

    def call():
        carry[0] = jax.block_until_ready(fn(carry[0], batches, key))

    t0 = time.perf_counter()
    call()
    return call, time.perf_counter() - t0


def _timed(call) -> float:
    t0 = time.perf_counter()
    call()
    return time.perf_counter() - t0


def make_row(name, seeds, updates, times, compile_s, call, trace_dir=None) -> dict:
    """A result row from one implementation's timed calls (median), traced once more under
    `trace_dir` if given."""
    us = 1e6 * statistics.median(times) / updates
    traced = processes = None
    if trace_dir:
        # one more call under the profiler (untimed), its device time per update by kernel
        traced, processes = trace_summary.trace_per_step(trace_dir, call, updates)
    return {
        "impl": name,
        "seeds": seeds,
        "us_per_update": us,
        "us_per_seed_update": us / seeds,
        "updates_per_s": seeds * 1e6 / us,
        "compile_s": compile_s,
        "times_s": times,
        "traced_kernels_per_update": traced,
        "trace_processes": processes,
    }


def time_impl(name, cfg, obs, act, seeds, updates, repeats, trace_dir=None) -> dict:
    """One implementation's row: compile, then `repeats` timed calls in a row."""
    call, compile_s = prepare_impl(name, cfg, obs, act, seeds, updates)
    times = [_timed(call) for _ in range(repeats)]
    return make_row(name, seeds, updates, times, compile_s, call, trace_dir)


def time_interleaved(names, cfg, obs, act, seeds, updates, repeats) -> list[dict]:
    """Rows of several implementations whose timed calls alternate, round by round (each
    round starting one implementation later), so a machine whose speed drifts while they run
    slows them alike. No traces: a traced call would fall between the timed ones."""
    prepared = {n: prepare_impl(n, cfg, obs, act, seeds, updates) for n in names}
    times = {n: [] for n in names}
    for r in range(repeats):
        for i in range(len(names)):
            n = names[(r + i) % len(names)]
            times[n].append(_timed(prepared[n][0]))
    return [make_row(n, seeds, updates, times[n], prepared[n][1], prepared[n][0]) for n in names]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--obs", type=int, default=11)
    p.add_argument("--act", type=int, default=3)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--updates", type=int, default=1000, help="updates per jitted call (scan)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    p.add_argument("--impls", nargs="+", default=list(IMPLS), choices=list(IMPLS))
    p.add_argument(
        "--kernels",
        action="store_true",
        help="also count each update's kernels and XLA's FLOP estimate (compile only)",
    )
    p.add_argument(
        "--trace",
        default=None,
        metavar="DIR",
        help="also trace one call per row under DIR/<row> and list its device time per update "
        "by kernel (benchmarks/trace_summary.py; keep DIR out of what a GPU call brings back)",
    )
    p.add_argument(
        "--interleave",
        action="store_true",
        help="compile every implementation of a seed count first, then alternate their timed "
        "calls round by round (to compare implementations on a machine whose speed drifts; "
        "not with --trace)",
    )
    p.add_argument("--out", type=str, default=None)
    a = p.parse_args(argv)
    if a.interleave and a.trace:
        p.error("--interleave times calls that alternate; --trace would fall between them")
    cfg = SACConfig(hidden_sizes=tuple(a.hidden), batch_size=a.batch)

    rows, stats = [], {}
    if a.kernels:
        for name in a.impls:
            stats[name] = k = compiled_update_stats(name, cfg, a.obs, a.act)
            print(
                f"  {name:18s} kernels per update: {k['kernels']}, "
                f"GFLOP per update: {k['flops'] / 1e9:.3f}",
                flush=True,
            )
    for seeds in a.seeds:
        if a.interleave:
            timed = time_interleaved(a.impls, cfg, a.obs, a.act, seeds, a.updates, a.repeats)
        else:
            timed = (
                time_impl(
                    name,
                    cfg,
                    a.obs,
                    a.act,
                    seeds,
                    a.updates,
                    a.repeats,
                    a.trace and os.path.join(a.trace, f"{name}_s{seeds}"),
                )
                for name in a.impls
            )
        for r in timed:  # rows are written as each is timed, so a cut-short run keeps them
            name = r["impl"]
            r["kernels_per_update"] = stats.get(name, {}).get("kernels")
            r["flops_per_update"] = stats.get(name, {}).get("flops")
            rows.append(r)
            print(f"  {name:18s} seeds={seeds}: {r['us_per_update']:9.1f} us/update", flush=True)
            if r["traced_kernels_per_update"] is not None:
                lines = trace_summary.format_rows(r["traced_kernels_per_update"], 8, unit="an upd")
                print("\n".join(lines), flush=True)
            if a.out:
                write_results(a.out, rows, a)

    dev = jax.devices()[0]
    header = (
        f"SAC update, batch {a.batch}, hidden {a.hidden}, obs {a.obs}, act {a.act}, "
        f"{a.updates} updates per call, median of {a.repeats}; "
        f"{dev.platform} {getattr(dev, 'device_kind', '')}"
    )
    print("\n" + header)
    print(f"{'impl':18s} {'seeds':>5s} {'us/update':>10s} {'us/seed-upd':>11s} {'vs floor':>9s}")
    for r in rows:
        floor = next((x for x in rows if x["impl"] == "floor" and x["seeds"] == r["seeds"]), None)
        rel = f"{r['us_per_update'] / floor['us_per_update']:.2f}x" if floor else "-"
        print(
            f"{r['impl']:18s} {r['seeds']:5d} {r['us_per_update']:10.1f} "
            f"{r['us_per_seed_update']:11.1f} {rel:>9s}"
        )
    return rows


if __name__ == "__main__":
    main()
