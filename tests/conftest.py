"""Test-session setup: one persistent XLA compilation cache shared by all tests and workers.

Many tests compile the same programs (an environment's step, an MBPO epoch of a tiny preset),
and on a 2-core CPU an MJX step costs 15-40 s to compile. With the cache the first test to
compile a program pays for it and the rest, in either xdist worker or in a benchmark run as a
child process, load it. The cache is keyed by the program, the compile options and the
jax/XLA version, so a hit is the same executable.
"""

from __future__ import annotations

import os
import pathlib

import jax

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation"

# LLVM at optimisation level 1 rather than XLA's default 3: on a cold cache (a CI clone) the
# suite spent most of its time compiling, and level 1 cut it from 852 to 729 s on this 2-core
# CPU with the run-time of the step-heavy tests unchanged (level 0 compiled faster still but ran
# Hopper's 60-step parity rollout 40x slower). The cache key hashes XLA_FLAGS, so no entry
# compiled at one level is loaded at another. A level given in XLA_FLAGS is kept.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=1"
    ).strip()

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
