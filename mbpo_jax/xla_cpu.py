"""XLA flags that make the CPU backend compile faster at low optimisation levels.

The test suite compiles at LLVM level 0 (tests/conftest.py), where XLA's newer MLIR fusion
emitters for the CPU compile slower than the loop emitters they replace: a point-mass MBPO
epoch took 13.1-18.7 s against 7.8-8.6 s, a Hopper step (compile and first step) 45.7-61.5 s
against 37.8-39.8 s, on a 2-core CPU (`benchmarks/xla_level.py` under each XLA_FLAGS;
benchmarks/RESULTS.md, "The CPU's loop emitters"), and the suite's cold run 1,132.6 s against
761.4 s; the loop emitters' level-0 code also runs MJX far faster. At XLA's default level 3
they save nothing: the README's quick start compiled in 279.1 s with them (session AT) against
280.1 s without (session AS, the same VM), so `mbpo-train` leaves XLA's choice alone.

The flags touch only the CPU backend's code generation: a GPU or TPU program is compiled as
before. XLA reads `XLA_FLAGS` once, when JAX first initialises a backend, so `prefer` must run
before the first computation, and a flag the user already gave (either value) is kept. From
jaxlib 0.11.1 on, the fusion emitters are XLA's only ones and nothing is set.
"""

from __future__ import annotations

import os
import re
from collections.abc import MutableMapping

# (name=value for XLA_FLAGS, the first jaxlib without the name): XLA aborts the process on a
# flag it does not know, and jaxlib 0.11.1 dropped this one with the loop emitters (0.10.0-0.11.0
# have it; read from each release's library)
_FLAGS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("--xla_cpu_use_fusion_emitters=false", (0, 11, 1)),
)


def fast_compile_flags(jaxlib_version: str | None = None) -> tuple[str, ...]:
    """The flags that a jaxlib release (the installed one by default) knows.

    Args:
        jaxlib_version: a version string such as "0.10.2" or "0.11.0.dev20260601".

    Returns:
        `--name=value` strings, possibly none.
    """
    if jaxlib_version is None:
        import jaxlib.version

        jaxlib_version = jaxlib.version.__version__
    match = re.match(r"(\d+)\.(\d+)\.(\d+)", jaxlib_version)
    if match is None:
        return ()
    version = tuple(int(part) for part in match.groups())
    return tuple(flag for flag, dropped in _FLAGS if version < dropped)


def prefer(
    flags: tuple[str, ...] | None = None, environ: MutableMapping[str, str] | None = None
) -> list[str]:
    """Append to `XLA_FLAGS` each of `flags` whose name it does not already set.

    Args:
        flags: `--name=value` strings; `fast_compile_flags()` by default.
        environ: the environment to edit; `os.environ` by default.

    Returns:
        The flags appended (empty when the user's XLA_FLAGS set them all, or this jaxlib has
        none of them).
    """
    flags = fast_compile_flags() if flags is None else flags
    environ = os.environ if environ is None else environ
    current = environ.get("XLA_FLAGS", "")
    given = {word.split("=", 1)[0] for word in current.split()}
    added = [flag for flag in flags if flag.split("=", 1)[0] not in given]
    if added:
        environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
    return added
