"""Per-feature mean/std statistics over the valid rows of a fixed-capacity array.

The dynamics ensemble standardises its inputs (obs, action) and targets (delta obs, reward) with
statistics of the training split, refit at every model fit (MBPO's `StandardScaler`, fit on the
training inputs after the holdout split). The arrays have a static capacity and a traced number
of valid rows, so the statistics are masked sums: no data-dependent shape, no retrace as the data
grows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# Features whose std is below this are left unscaled (std treated as 1), as MBPO's scaler does
# for sigma < 1e-12; a slightly larger floor keeps float32 constant features finite.
MIN_STD = 1e-6


@struct.dataclass
class NormalizerState:
    """Mean and variance of each feature.

    Attributes:
        mean: float32 [D] feature means.
        var: float32 [D] feature (population) variances.
        count: float32 scalar, number of rows the statistics summarise (0 for `init`).
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @property
    def std(self) -> jax.Array:
        """float32 [D] standard deviation, 1 where it is below `MIN_STD` (constant features)."""
        std = jnp.sqrt(jnp.maximum(self.var, 0.0))
        return jnp.where(std < MIN_STD, 1.0, std)


def init(dim: int) -> NormalizerState:
    """Identity statistics (mean 0, variance 1, count 0).

    Args:
        dim: number of features D.

    Returns:
        A NormalizerState for which `normalize` is the identity.
    """
    return NormalizerState(
        mean=jnp.zeros((dim,), jnp.float32),
        var=jnp.ones((dim,), jnp.float32),
        count=jnp.float32(0.0),
    )


def _row_weights(x: jax.Array, size: jax.Array | int | None, mask: jax.Array | None) -> jax.Array:
    rows = x.shape[0]
    if mask is not None:
        return mask.astype(jnp.float32)
    if size is not None:
        return (jnp.arange(rows) < size).astype(jnp.float32)
    return jnp.ones((rows,), jnp.float32)


def fit(
    x: jax.Array, size: jax.Array | int | None = None, mask: jax.Array | None = None
) -> NormalizerState:
    """Statistics of the valid rows of `x` (two-pass masked mean and variance).

    With no valid row the identity statistics are returned.

    Args:
        x: [C, D] data with a static capacity C.
        size: optional (traced) int, rows [0, size) are valid.
        mask: optional bool [C] of valid rows; takes precedence over `size`.
            With neither, every row is valid.

    Returns:
        NormalizerState of the valid rows.
    """
    x = x.astype(jnp.float32)
    w = _row_weights(x, size, mask)
    n = jnp.sum(w)
    denom = jnp.maximum(n, 1.0)
    mean = jnp.sum(w[:, None] * x, axis=0) / denom
    var = jnp.sum(w[:, None] * jnp.square(x - mean), axis=0) / denom
    empty = n <= 0
    return NormalizerState(
        mean=jnp.where(empty, 0.0, mean), var=jnp.where(empty, 1.0, var), count=n
    )


def update(
    state: NormalizerState,
    x: jax.Array,
    size: jax.Array | int | None = None,
    mask: jax.Array | None = None,
) -> NormalizerState:
    """Running statistics: merges the valid rows of `x` into `state`.

    Uses the pairwise merge of Chan, Golub & LeVeque (1979) for the mean and the sum of squared
    deviations, so `update(fit(a), b) == fit(concat(a, b))` up to rounding.

    Args:
        state: current statistics (count 0 means none yet).
        x: [C, D] new data.
        size: optional (traced) int, rows [0, size) of `x` are valid.
        mask: optional bool [C] of valid rows; takes precedence over `size`.

    Returns:
        The merged NormalizerState.
    """
    batch = fit(x, size, mask)
    n_a, n_b = state.count, batch.count
    n = n_a + n_b
    denom = jnp.maximum(n, 1.0)
    delta = batch.mean - state.mean
    mean = state.mean + delta * n_b / denom
    m2 = state.var * n_a + batch.var * n_b + jnp.square(delta) * n_a * n_b / denom
    var = m2 / denom
    empty = n <= 0
    return NormalizerState(
        mean=jnp.where(empty, 0.0, mean), var=jnp.where(empty, 1.0, var), count=n
    )


def normalize(state: NormalizerState, x: jax.Array) -> jax.Array:
    """(x - mean) / std, broadcast over leading axes of x [..., D]."""
    return (x - state.mean) / state.std


def denormalize(state: NormalizerState, x: jax.Array) -> jax.Array:
    """x * std + mean, the inverse of `normalize`, for x [..., D]."""
    return x * state.std + state.mean
