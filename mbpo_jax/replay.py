"""Fixed-capacity replay buffer as a pytree.

The capacity is static and the current size is a traced scalar, so a buffer that fills up never
changes a shape and never triggers a recompile (DESIGN.md, "Rules of thumb").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mbpo_jax.types import Transition


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of transitions.

    Attributes:
        data: Transition whose leaves have a leading [capacity] axis.
        size: int32 scalar, number of valid rows (saturates at capacity).
        pos: int32 scalar, next row to write.
        capacity: static number of rows.
    """

    data: Transition
    size: jax.Array
    pos: jax.Array
    capacity: int = struct.field(pytree_node=False)


def init(example: Transition, capacity: int) -> ReplayBuffer:
    """Allocates an empty buffer shaped like `example` (leaves without a batch axis).

    Args:
        example: one transition; only shapes and dtypes are used.
        capacity: number of rows; must be positive.

    Returns:
        An empty ReplayBuffer.
    """
    if capacity <= 0:
        raise ValueError(f"replay capacity must be positive, got {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example
    )
    return ReplayBuffer(data=data, size=jnp.int32(0), pos=jnp.int32(0), capacity=capacity)


def insert(buf: ReplayBuffer, batch: Transition, mask: jax.Array | None = None) -> ReplayBuffer:
    """Writes a batch of rows at the ring position, optionally only the masked ones.

    Masked-out rows are dropped and the kept rows are written contiguously, so a model rollout
    whose samples terminated early fills the buffer without holes.

    Args:
        buf: the buffer.
        batch: Transition with leaves [n, ...]; n must not exceed the capacity.
        mask: optional bool [n]; rows where it is False are not written.

    Returns:
        The updated buffer.
    """
    n = jax.tree.leaves(batch)[0].shape[0]
    if n > buf.capacity:
        raise ValueError(f"cannot insert {n} rows into a buffer of capacity {buf.capacity}")
    if mask is None:
        offsets = jnp.arange(n, dtype=jnp.int32)
        count = jnp.int32(n)
        idx = (buf.pos + offsets) % buf.capacity
    else:
        mask = mask.astype(bool)
        offsets = jnp.cumsum(mask, dtype=jnp.int32) - 1
        count = offsets[-1] + 1 if n > 0 else jnp.int32(0)
        # Out-of-range index + mode="drop" discards the row without a data-dependent shape.
        idx = jnp.where(mask, (buf.pos + offsets) % buf.capacity, buf.capacity)
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype), mode="drop"), buf.data, batch)
    return buf.replace(
        data=data,
        size=jnp.minimum(buf.size + count, buf.capacity),
        pos=(buf.pos + count) % buf.capacity,
    )


def sample(buf: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Draws `batch_size` rows uniformly, with replacement, from the valid part.

    An empty buffer returns row 0 (zeros); callers gate on `buf.size` where that matters.

    Args:
        buf: the buffer.
        key: PRNG key.
        batch_size: static number of rows.

    Returns:
        Transition with leaves [batch_size, ...].
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)


def grow(buf: ReplayBuffer, capacity: int) -> ReplayBuffer:
    """A larger buffer holding the same rows (oldest first), e.g. when a run is extended.

    Args:
        buf: the buffer (on the host or device; not traced: capacity is static).
        capacity: new capacity, at least the old one.

    Returns:
        A buffer of the new capacity with the same size and contents.
    """
    if capacity < buf.capacity:
        raise ValueError(f"cannot shrink a buffer from {buf.capacity} to {capacity} rows")
    if capacity == buf.capacity:
        return buf
    # unroll the ring so that the oldest row comes first and writing continues after the last
    start = jnp.where(buf.size == buf.capacity, buf.pos, 0)
    order = (start + jnp.arange(buf.capacity)) % buf.capacity
    pad = capacity - buf.capacity
    data = jax.tree.map(
        lambda d: jnp.concatenate([d[order], jnp.zeros((pad, *d.shape[1:]), d.dtype)]), buf.data
    )
    # pos is a new array, not `size` itself: a donated state must not alias two leaves
    return ReplayBuffer(data=data, size=buf.size, pos=buf.size % capacity, capacity=capacity)
