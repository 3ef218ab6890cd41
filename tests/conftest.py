"""Test-session setup: one persistent XLA compilation cache shared by all tests and workers.

Many tests compile the same programs (an environment's step, an MBPO epoch of a tiny preset),
and on a 2-core CPU an MJX step costs 15-40 s to compile. With the cache the first test to
compile a program pays for it and the rest, in either xdist worker or in a benchmark run as a
child process, load it. The cache is keyed by the program, the compile options and the
jax/XLA version, so a hit is the same executable.
"""

from __future__ import annotations

import functools
import os
import pathlib

import jax
import pytest

from mbpo_jax import xla_cpu

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation"

# LLVM at optimisation level 0 rather than XLA's default 3: on a cold cache (a CI clone) the
# suite spends most of its time compiling, and level 0 compiles a point-mass MBPO epoch in 9.8
# s against 14.8 s at level 1 and an MJX Hopper step in 35.2 s against 42.3 s on this 2-core
# CPU. Unoptimised code runs MJX's many small loops slowly, though (five Hopper steps at batch
# 24: 12.02 s against 0.06 s; benchmarks/xla_level.py), so programs that run more than a few
# MJX steps are compiled through the `jit_many_steps` fixture, at level 1. The cache key hashes
# XLA_FLAGS and the compile options, so no entry compiled at one level is loaded at another. A
# level given in XLA_FLAGS is kept (and `jit_many_steps` then keeps it too).
_LEVEL_FLAG = "--xla_backend_optimization_level"
# decided once, by the first process: xdist workers and child processes inherit the XLA_FLAGS
# set here, and must not take this file's level for one the user gave
os.environ.setdefault(
    "MBPO_TEST_XLA_LEVEL_GIVEN", str(int(_LEVEL_FLAG in os.environ.get("XLA_FLAGS", "")))
)
_LEVEL_GIVEN = os.environ["MBPO_TEST_XLA_LEVEL_GIVEN"] == "1"
if not _LEVEL_GIVEN:
    xla_cpu.prefer((f"{_LEVEL_FLAG}=0",))
# and the CPU's loop emitters, where this jaxlib has them: at level 0 they compile the suite's
# programs faster than the MLIR fusion emitters (mbpo_jax/xla_cpu.py; the suite's cold run
# 1,133 -> 761 s on one VM, RESULTS.md; at mbpo-train's level 3 they save nothing). Their
# level-0 code also runs MJX far faster (five Hopper steps at batch 24: 0.35 s against 18.50),
# but compiling `jit_many_steps`' programs at level 0 too made their three files no faster
# beyond this VM's noise (a trial in session AT), so those stay at level 1.
xla_cpu.prefer()

if os.environ.get("MBPO_TEST_JAX_CACHE", "1") != "0":
    _CACHE.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))  # for child processes
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

# MBPO_TEST_COMPILE_LOG=FILE appends one line per XLA compile of 1 s or more: the test that ran
# it, the program and the seconds (tab-separated), to find which programs a cold run pays for.
if os.environ.get("MBPO_TEST_COMPILE_LOG"):
    import logging
    import re

    class _CompileLog(logging.Handler):
        _PATTERN = re.compile(r"Finished XLA compilation of (.+) in ([0-9.e+-]+) sec")

        def emit(self, record: logging.LogRecord) -> None:
            match = self._PATTERN.match(record.getMessage())
            if match and float(match.group(2)) >= 1.0:
                test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
                with open(os.environ["MBPO_TEST_COMPILE_LOG"], "a") as f:
                    f.write(f"{test}\t{match.group(1)}\t{float(match.group(2)):.1f}\n")

    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax._src.dispatch").addHandler(_CompileLog())


@pytest.fixture(scope="session")
def jit_many_steps():
    """`jax.jit` for a program that runs many MJX steps: compiled at LLVM level 1 (see above).

    Returns:
        a function like `jax.jit(fun)`; also `jit_many_steps.options`, its compile options.
    """
    options = {} if _LEVEL_GIVEN else {"xla_backend_optimization_level": 1}
    jit = functools.partial(jax.jit, compiler_options=options or None)
    jit.options = options
    return jit


def _while_predicate_shapes(jaxpr) -> list[tuple[int, ...]]:
    """The predicate shape of every `while` in `jaxpr`, nested ones included, depth first: a
    loop vmapped with a batched predicate shows the batch in it, a shared one shows ()."""
    found = []

    def walk(j):
        for eqn in j.eqns:
            if eqn.primitive.name == "while":
                found.append(eqn.params["cond_jaxpr"].jaxpr.outvars[0].aval.shape)
            for value in eqn.params.values():
                for sub in value if isinstance(value, tuple) else (value,):
                    sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr's own jaxpr
                    if hasattr(sub, "eqns"):
                        walk(sub)

    walk(jaxpr)
    return found


@pytest.fixture(scope="session")
def while_predicates():
    """`fn(jaxpr) -> [shape, ...]`: the predicate shapes of its while loops (see above)."""
    return _while_predicate_shapes


def _tiny_branching(obs, act, members, hidden, sac_config, model_capacity):
    """A small ensemble (untrained, 2 elites), a SAC agent and the two buffers branched
    rollouts read and write: D_env of 64 random states whose next states equal them, and an
    empty D_model of `model_capacity` rows."""
    import jax.numpy as jnp

    from mbpo_jax import replay
    from mbpo_jax.dynamics import DynamicsEnsemble, EnsembleConfig
    from mbpo_jax.sac import SAC
    from mbpo_jax.types import Transition

    model = DynamicsEnsemble(
        EnsembleConfig(num_members=members, num_elites=2, hidden_sizes=hidden, weight_decays=None),
        obs,
        act,
    )
    example = Transition(jnp.zeros(obs), jnp.zeros(act), jnp.float32(0), jnp.zeros(obs),
                         jnp.float32(0))  # fmt: skip
    data = jax.random.normal(jax.random.PRNGKey(0), (64, obs))
    env_buf = replay.insert(
        replay.init(example, 64),
        Transition(data, jnp.zeros((64, act)), jnp.zeros(64), data, jnp.zeros(64)),
    )
    model_state = model.init(jax.random.PRNGKey(1))
    return (
        model,
        model_state,
        SAC(sac_config, obs, act),
        env_buf,
        replay.init(example, model_capacity),
    )


@pytest.fixture(scope="session")
def tiny_branching():
    """`fn(obs, act, members, hidden, sac_config, model_capacity)` -> (model, model_state,
    sac, env_buf, model_buf): the setup of the rollout and exploration tests (see above)."""
    return _tiny_branching
