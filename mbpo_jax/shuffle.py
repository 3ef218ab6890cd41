"""Epoch orders for minibatch training without a sort per epoch.

`DynamicsEnsemble.fit` shuffles the training rows of every member once per epoch. The rows sit
in a fixed-capacity buffer whose valid size is traced, so a sort-based shuffle sorts the whole
capacity C every epoch: M * C log C work per epoch however few rows are valid, which on an H100
made an early 8-seed fit cost 21x a 1-seed fit (benchmarks/RESULTS.md, session M).

Here the only sort is the one per fit that already exists (the holdout split's uniform
permutation `pi`, which puts the n training rows in uniform random order), and epoch e visits
position

    p_e(j) = (a_e * j + b_e) mod n,    j = 0 .. n - 1,

with a_e a uniform random unit mod n (gcd(a_e, n) = 1, so j -> p_e(j) is a bijection of
0..n-1) and b_e uniform in [0, n). Every epoch still visits every valid row exactly once, and
since `pi` is uniform the rows of a minibatch are a uniform random set in every epoch. Two rows
at distance d in `pi` share a minibatch of epoch e when a_e^-1 d mod n lands within a batch
length of 0; over a uniform unit a_e and offset b_e that has about the probability it has
under a fresh uniform shuffle, independently across epochs (tests/test_shuffle.py measures
it). Not exactly: a_e^-1 d is a multiple of gcd(d, n), so rows whose distance shares a factor
of at least the batch length with n never meet within one fit; `pi` is redrawn every fit. The
cost per minibatch is O(batch) integer work instead of a share of an O(C log C) sort.

All arithmetic stays in int32 without overflow: products a * j are never formed; offsets are
prefix sums mod n (each partial sum < 2n), which needs n < 2^30.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PRNGKey = jax.Array


def _euclid_steps(bound: int) -> int:
    """Division steps that suffice for gcd(x, y) with 0 <= x, y < bound (Lame's theorem)."""
    # gcd of inputs below F_{k+2} (Fibonacci) takes at most k division steps.
    f0, f1, k = 1, 2, 1
    while f1 < bound:
        f0, f1, k = f1, f0 + f1, k + 1
    return k + 1


def gcd(x: jax.Array, y: jax.Array, bound: int) -> jax.Array:
    """Elementwise greatest common divisor of non-negative int32 arrays below `bound`.

    Euclid's algorithm with a static number of steps (enough for any inputs below `bound`),
    unrolled, so it compiles to straight-line elementwise code without a data-dependent loop.

    Args:
        x, y: int32 arrays (broadcastable), 0 <= x, y < bound.
        bound: static upper bound on the inputs.

    Returns:
        int32 array of gcd(x, y); gcd(x, 0) = x.
    """

    def step(_, xy):
        a, b = xy
        nonzero = b > 0
        return jnp.where(nonzero, b, a), jnp.where(nonzero, a % jnp.maximum(b, 1), 0)

    x, y = jnp.broadcast_arrays(jnp.asarray(x, jnp.int32), jnp.asarray(y, jnp.int32))
    g, _ = jax.lax.fori_loop(0, _euclid_steps(bound), step, (x, y), unroll=True)
    return g


def random_units(
    key: PRNGKey, n: jax.Array, shape: tuple[int, ...], bound: int, tries: int = 64
) -> jax.Array:
    """Uniform random units mod n: integers a in [1, n) with gcd(a, n) = 1.

    Rejection sampling: `tries` uniform draws from [1, n) per entry, the first unit kept, so
    the result is uniform over the units. If all draws fail (probability (1 - phi(n)/n)^tries,
    below 1.5e-5 for n < 2^31 at 64 tries) the entry is 1, still a unit.

    Args:
        key: PRNG key.
        n: int32 scalar modulus (traced), 1 <= n < bound; n = 1 gives 0, the only residue.
        shape: static output shape.
        bound: static upper bound on n.
        tries: static number of draws per entry.

    Returns:
        int32 array of `shape`.
    """
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    draws = jax.random.randint(key, (*shape, tries), 1, jnp.maximum(n, 2), dtype=jnp.int32)
    ok = gcd(draws, n, bound) == 1
    first = jnp.argmax(ok, axis=-1)
    a = jnp.take_along_axis(draws, first[..., None], axis=-1)[..., 0]
    a = jnp.where(jnp.any(ok, axis=-1), a, 1)
    return jnp.where(n > 1, a, 0)


def multiples_mod(a: jax.Array, n: jax.Array, length: int) -> jax.Array:
    """(i * a) mod n for i = 0 .. length, without forming i * a.

    Args:
        a: int32 [...], 0 <= a < n.
        n: int32 scalar, 1 <= n < 2^30.
        length: static.

    Returns:
        int32 [..., length + 1]; entry i is (i * a) mod n.
    """
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    steps = jnp.broadcast_to(a[..., None], (*a.shape, length)).astype(jnp.int32)
    sums = jax.lax.associative_scan(lambda u, v: (u + v) % n, steps, axis=-1)
    return jnp.concatenate([jnp.zeros_like(sums[..., :1]), sums], axis=-1)


def affine_orders(
    key: PRNGKey, n: jax.Array, shape: tuple[int, ...], length: int, bound: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Draws the epoch's affine orders p(j) = (a j + b) mod n, one per entry of `shape`.

    Minibatch k (rows j = k * length + i, i < length) visits positions (base_k + offsets_i)
    mod n, with base_0 = b and base_{k+1} = (base_k + stride) mod n.

    Args:
        key: PRNG key.
        n: int32 scalar, the number of positions (traced), 0 <= n < min(bound, 2^30).
        shape: static, e.g. (M,) for one order per member.
        length: static minibatch length.
        bound: static upper bound on n.

    Returns:
        (base, offsets, stride): int32 [*shape], [*shape, length], [*shape]; all in [0, n).
    """
    ka, kb = jax.random.split(key)
    n_safe = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    a = random_units(ka, n_safe, shape, bound)
    b = jax.random.randint(kb, shape, 0, n_safe, dtype=jnp.int32)
    mult = multiples_mod(a, n_safe, length)
    return b, mult[..., :length], mult[..., length]
