"""Shared pytree types that flow between the modules."""

from typing import NamedTuple

import jax

PRNGKey = jax.Array

# The name of the vmap axis over seeds in the compiled training steps (MBPO's model phase, the
# planners' MBRL epoch): the seeds' fits share their minibatch and holdout loops' trip counts
# over it (`DynamicsEnsemble.fit`'s `axis_name`).
SEED_AXIS = "seeds"


class Transition(NamedTuple):
    """One environment (or model) transition; leaves may carry any leading batch axes.

    Attributes:
        obs: [..., obs_size] observation before the step.
        action: [..., action_size] action in [-1, 1].
        reward: [...] reward of the step.
        next_obs: [..., obs_size] observation after the step (the true final observation at an
            episode end, never the auto-reset one).
        terminal: [...] float32, 1.0 where the episode terminated (no bootstrapping). Truncation by
            a time limit is not terminal.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
