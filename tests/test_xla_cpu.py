"""mbpo_jax.xla_cpu: the CPU compile flags are added only where the user gave none, this jaxlib
accepts them (XLA aborts on an unknown flag), and they change the program XLA builds."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import pytest

from mbpo_jax import xla_cpu

FLAG = "--xla_cpu_use_fusion_emitters=false"


def test_only_the_jaxlib_releases_that_know_the_flag_get_it():
    # jaxlib 0.11.1 dropped it; on a release without it, XLA would abort the process
    for version in ("0.10.0", "0.10.2", "0.11.0", "0.11.0.dev20260601"):
        assert xla_cpu.fast_compile_flags(version) == (FLAG,), version
    for version in ("0.11.1", "0.11.2", "0.12.0", "1.0.0", "unknown"):
        assert xla_cpu.fast_compile_flags(version) == (), version


def test_prefer_appends_only_the_flags_the_user_did_not_set():
    env = {}
    assert xla_cpu.prefer((FLAG,), environ=env) == [FLAG] and env["XLA_FLAGS"] == FLAG
    assert xla_cpu.prefer((FLAG,), environ=env) == [] and env["XLA_FLAGS"] == FLAG  # idempotent
    assert xla_cpu.prefer((), environ=env) == [] and env["XLA_FLAGS"] == FLAG
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=0"}
    xla_cpu.prefer((FLAG,), environ=env)
    assert env["XLA_FLAGS"] == f"--xla_backend_optimization_level=0 {FLAG}"
    # the user's value wins, whichever it is
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --xla_cpu_enable_fast_math=false"}
    assert xla_cpu.prefer((FLAG,), environ=env) == []
    assert env["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true --xla_cpu_enable_fast_math=false"
    # a name that merely starts like the flag's does not count as setting it
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters_x=1"}
    assert xla_cpu.prefer((FLAG,), environ=env) == [FLAG]


_CODE = """
import jax, jax.numpy as jnp
fun = jax.jit(lambda x: (jnp.sin(x) * 2 + 1).sum() + jnp.cos(x).max())
print(fun.lower(jnp.ones((64, 8))).compile().as_text(), end="")
"""


def _compiled_text(xla_flags: str) -> str:
    env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu")
    run = [sys.executable, "-c", _CODE]
    return subprocess.run(run, env=env, capture_output=True, text=True, check=True).stdout


def test_this_jaxlib_accepts_the_flags_and_they_change_the_cpu_program():
    if not xla_cpu.fast_compile_flags():
        pytest.skip("this jaxlib has none of the flags")
    # conftest set them for this process, whose CPU backend runs on them
    flags = os.environ["XLA_FLAGS"].split()
    assert FLAG in flags and jax.default_backend() == "cpu"
    with_flags = _compiled_text(" ".join(flags))  # check=True: an unknown flag aborts XLA
    without = _compiled_text(" ".join(f for f in flags if f != FLAG))
    # the MLIR fusion emitters wrap single ops (a cosine, a reduce-window) in fusions of their
    # own, which the loop emitters compile as plain ops
    assert with_flags.count(" fusion(") < without.count(" fusion(")
