"""mbpo-jax: Model-Based Policy Optimization end to end in JAX."""

__version__ = "0.1.0"
