"""The sort-free epoch orders of mbpo_jax/shuffle.py against independent numpy/math results."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import shuffle


def test_gcd_matches_math_gcd_including_worst_case_inputs():
    rng = np.random.default_rng(0)
    bound = 200_000
    x = rng.integers(0, bound, 500)
    y = rng.integers(0, bound, 500)
    # Consecutive Fibonacci numbers take the most Euclid steps (Lame): the step count must hold.
    fib = [1, 2]
    while fib[-1] + fib[-2] < bound:
        fib.append(fib[-1] + fib[-2])
    x = np.concatenate([x, fib[1:], [0, 7, 0]])
    y = np.concatenate([y, fib[:-1], [5, 0, 0]])
    got = np.asarray(jax.jit(lambda a, b: shuffle.gcd(a, b, bound))(x, y))
    want = np.array([math.gcd(int(a), int(b)) for a, b in zip(x, y, strict=True)])
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n", [2, 12, 97, 360, 30_030, 131_072])
def test_random_units_are_units_and_uniform(n):
    units = jax.jit(shuffle.random_units, static_argnums=(2, 3))
    a = np.asarray(units(jax.random.PRNGKey(n), jnp.int32(n), (4000,), 200_000))
    assert a.dtype == np.int32
    assert ((a >= 1) & (a < n)).all()
    assert all(math.gcd(int(v), n) == 1 for v in a)
    if n == 12:  # units 1, 5, 7, 11: each about a quarter (binomial sd 27 of 1000)
        counts = np.bincount(a, minlength=12)[[1, 5, 7, 11]]
        assert np.abs(counts - 1000).max() < 120, counts


def test_random_units_of_one_is_zero():
    a = shuffle.random_units(jax.random.PRNGKey(0), jnp.int32(1), (3,), 10)
    np.testing.assert_array_equal(a, 0)


def test_multiples_mod_matches_int64_products():
    n = 2**29 + 11  # products i * a overflow int32 here; prefix sums must not
    a = np.array([1, 12_345_677, n - 1, 2**28], np.int64)
    multiples = jax.jit(shuffle.multiples_mod, static_argnums=2)
    got = np.asarray(multiples(jnp.asarray(a, jnp.int32), jnp.int32(n), 300))
    want = (np.arange(301)[None, :] * a[:, None]) % n
    np.testing.assert_array_equal(got, want)


def _epoch_positions(key, n, bs, members):
    """The positions `fit` visits in one epoch, minibatch by minibatch: int [M, k * bs]."""
    orders = jax.jit(shuffle.affine_orders, static_argnums=(2, 3, 4))
    base, offsets, stride = map(np.asarray, orders(key, n, (members,), bs, 10**6))
    pos = []
    for _ in range(-(-n // bs)):
        pos.append((base[:, None] + offsets) % n)
        base = (base + stride) % n
    return np.concatenate(pos, axis=1)


@pytest.mark.parametrize("n,bs", [(1, 4), (7, 4), (256, 256), (1000, 64), (4099, 256)])
def test_every_epoch_visits_every_position_once(n, bs):
    pos = _epoch_positions(jax.random.PRNGKey(n), n, bs, members=3)
    for m in range(3):
        np.testing.assert_array_equal(np.sort(pos[m, :n]), np.arange(n))


def test_minibatch_pairs_change_between_epochs_as_under_a_fresh_shuffle():
    # Under a uniform shuffle two given rows share one of the 64-row minibatches of a 1024-row
    # epoch with probability 63 / 1023. Neighbours in the fit's order must not stay together
    # (a rotation would keep them together in 63 of 64 epochs), nor stay apart.
    n, bs, epochs = 1024, 64, 3000
    pos = _epoch_positions(jax.random.PRNGKey(1), n, bs, members=epochs)  # one row an epoch
    batch_of = np.empty_like(pos)
    np.put_along_axis(batch_of, pos, np.arange(n)[None, :] // bs, axis=1)
    together = {d: int((batch_of[:, 0] == batch_of[:, d]).sum()) for d in (1, 5, 300)}
    p = (bs - 1) / (n - 1)
    sd = math.sqrt(epochs * p * (1 - p))
    for d, count in together.items():
        assert abs(count - epochs * p) < 5 * sd, (d, count, epochs * p)
    # The documented exception: a distance sharing a factor >= bs with n (512 = n / 2) stays
    # a multiple of 512 under every unit, so those two rows never meet within one fit.
    assert not (batch_of[:, 0] == batch_of[:, 512]).any()
