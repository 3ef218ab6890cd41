"""MJX's Newton constraint solver with a fixed trip count instead of a `while_loop`.

`mujoco.mjx`'s `solver.solve` runs its Newton iterations in a `jax.lax.while_loop` whose
condition mixes the iteration cap with convergence tests. XLA cannot count the trips of such a
loop, so on a GPU each iteration copies its predicate back to the host and waits for it: a host
round trip per Newton iteration, per forward pass (Hopper's RK4 makes 16 forward passes per
environment step). This module tests whether those round trips bound the small-batch step.

They do not. On an H100 at batch 4 the fixed loop steps Hopper at 302 env steps/s against
the while loop's 423, and HalfCheetah at 822 against 994; the CPU shows the same order
(benchmarks/RESULTS.md, "Optimisation attempts"). The while loop stops when the whole batch has
converged, often before the 4-iteration cap of `fast`, and the iterations it saves cost more
than its round trips. So every physics mode keeps MJX's while loop by default, and "fixed"
stays selectable (`envs.base.parse_physics`) to repeat the measurement.

`fixed_newton_loop(n)` swaps that one loop, while MJX is traced, for a `lax.scan` of `n` steps
that applies the body only while MJX's own condition holds and keeps the carry otherwise.
Because MJX's condition includes `iterations < n`, the result is the same as the while loop's
(its last `n`-th trip is a no-op exactly when the while loop would have stopped earlier), and
under `vmap` it is what the batched while loop computes anyway: the body for every element,
selected by each element's own condition, until the slowest one is done. The scan's trip count
is static, so XLA runs it without reading anything back.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
from mujoco.mjx._src import solver as _mjx_solver

LOOPS = ("while", "fixed")

_state = threading.local()


def bounded_while(
    cond_fun: Callable[[Any], jax.Array],
    body_fun: Callable[[Any], Any],
    init_val: Any,
    max_iter: int,
) -> Any:
    """`while cond_fun(v): v = body_fun(v)` as a `lax.scan` of `max_iter` guarded steps.

    Equal to `lax.while_loop` whenever the loop stops within `max_iter` trips (MJX's Newton
    loop does: its condition caps the iteration count). The body runs on every trip, also
    after the condition turned false, and its result is then discarded.
    """
    if max_iter < 1:
        raise ValueError(f"bounded_while needs max_iter >= 1, got {max_iter}")

    def step(val: Any, _: None) -> tuple[Any, None]:
        go = cond_fun(val)
        new = body_fun(val)
        return jax.tree.map(lambda n, o: jnp.where(go, n, o), new, val), None

    return jax.lax.scan(step, init_val, None, length=max_iter)[0]


class _Lax:
    """`jax.lax` for MJX's solver module, with its Newton `while_loop` bounded."""

    def __getattr__(self, name: str) -> Any:
        return getattr(jax.lax, name)

    @staticmethod
    def while_loop(cond_fun: Callable, body_fun: Callable, init_val: Any) -> Any:
        max_iter = getattr(_state, "max_iter", None)
        # only the Newton loop (its carry is the solver's Context) and only inside the context
        if max_iter is None or not isinstance(init_val, _mjx_solver.Context):
            return jax.lax.while_loop(cond_fun, body_fun, init_val)
        return bounded_while(cond_fun, body_fun, init_val, max_iter)


class _Jax:
    """The `jax` module as MJX's solver module sees it: all of jax, with `lax` = `_Lax()`."""

    lax = _Lax()

    def __getattr__(self, name: str) -> Any:
        return getattr(jax, name)


def _install() -> None:
    """Points MJX's solver module at `_Jax` (once); outside the context it behaves as jax."""
    if not hasattr(_mjx_solver, "solve") or not hasattr(_mjx_solver, "Context"):
        raise RuntimeError(
            "this mujoco-mjx has no mjx._src.solver.solve/Context; the fixed Newton loop "
            "cannot be used with it (use physics '... while')"
        )
    if not isinstance(_mjx_solver.jax, _Jax):
        _mjx_solver.jax = _Jax()


@contextlib.contextmanager
def fixed_newton_loop(max_iter: int) -> Iterator[None]:
    """While tracing inside this context, MJX's Newton loop runs exactly `max_iter` trips.

    Use it around the `mjx.step` / `mjx.forward` calls being traced, with `max_iter` the
    model's `opt.iterations`; compiled functions keep whichever loop they were traced with.
    """
    if max_iter < 1:
        raise ValueError(f"fixed_newton_loop needs max_iter >= 1, got {max_iter}")
    _install()
    previous = getattr(_state, "max_iter", None)
    _state.max_iter = int(max_iter)
    try:
        yield
    finally:
        _state.max_iter = previous
