"""Bridges a version skew between Brax's training code and the installed JAX.

Brax 0.14's `brax.training` agents call `jax.device_put_replicated`, which JAX 0.10 removed.
The project's own code never needs it; only runs of Brax's agents (the Brax SAC comparison and
its test) do.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """Stand-in for `jax.device_put_replicated`: a leading device axis that `pmap` shards."""
    stacked = jax.tree.map(lambda v: jnp.stack([jnp.asarray(v)] * len(devices)), x)
    return jax.device_put(stacked, devices[0]) if len(devices) == 1 else stacked


def patch_jax() -> None:
    """Installs the stand-in where this JAX lacks `device_put_replicated`; else does nothing."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
