"""Adapters from a `DynamicsEnsemble` to a planner's `PlanningModel` (PETS trajectory sampling).

The ensemble's contract (DEVELOPING.md): `model.step(state, obs [N, O], action [N, A], key,
mode=..., member_idx=...) -> (next_obs, reward)` with modes "random_elite", "stratified_elite",
"member", "mean", and `state.elites` int32 [B]. The planner passes the particle index of each
row, which is what TS-inf needs to keep a particle on one member for the whole horizon. TS-1
uses "stratified_elite": each row's elite is uniform as in PETS, but the rows are split evenly
over the elites so each row is evaluated by one network instead of all B (Chua et al. 2018,
section 5; MBPO's rollouts do the same by default, `MBPOConfig.rollout_elites`).
"""

from __future__ import annotations

from typing import Any

import jax

from mbpo_jax.planners.common import PlanningModel, RewardFn, TerminationFn

PROPAGATIONS = ("ts1", "tsinf", "mean")


def member_of_particle(elites: jax.Array, particle: jax.Array) -> jax.Array:
    """TS-inf assignment: particle j uses elite `elites[j % B]` at every step.

    PETS draws a bootstrap per particle at t = 0 and keeps it; assigning them round-robin
    instead gives every elite the same number of particles (stratified, lower variance), and
    the same assignment for every candidate (common random numbers when comparing candidates).

    Args:
        elites: int32 [B] elite member indices.
        particle: int32 [R] particle index of each row.

    Returns:
        int32 [R] member index of each row.
    """
    return elites[particle % elites.shape[0]]


def ensemble_model(
    model: Any,
    reward_fn: RewardFn,
    termination_fn: TerminationFn | None = None,
    propagation: str = "ts1",
) -> PlanningModel:
    """A `PlanningModel` whose dynamics are a learned ensemble; params = the EnsembleState.

    Args:
        model: a `DynamicsEnsemble` (hashable; static under jit).
        reward_fn: the environment's reward function of (obs, action, next_obs).
        termination_fn: the environment's termination function, or None.
        propagation: "ts1" (PETS TS-1: a uniformly random elite per row and step, drawn
            stratified over the rows - each elite gets an equal share of the rows of a step -
            with mode "stratified_elite", one network pass per row),
            "tsinf" (PETS TS-inf: one elite per particle for the horizon, mode "member"), or
            "mean" (the elites' mean prediction, no sampling; Nagabandi-style deterministic).

    Returns:
        The planning model; pass the ensemble state as `params` to `plan`.
    """
    if propagation not in PROPAGATIONS:
        raise ValueError(f"unknown propagation {propagation!r}; valid: {', '.join(PROPAGATIONS)}")
    if propagation == "ts1":

        def dynamics_fn(state, obs, action, key, particle):
            del particle
            return model.step(state, obs, action, key, mode="stratified_elite")[0]

    elif propagation == "tsinf":

        def dynamics_fn(state, obs, action, key, particle):
            member = member_of_particle(state.elites, particle)
            return model.step(state, obs, action, key, mode="member", member_idx=member)[0]

    else:

        def dynamics_fn(state, obs, action, key, particle):
            del particle
            return model.step(state, obs, action, key, mode="mean")[0]

    return _EnsembleModel(dynamics_fn, reward_fn, termination_fn, model, propagation)


class _EnsembleModel(PlanningModel):
    """PlanningModel whose hash/equality come from (model, propagation, reward, termination),
    so rebuilding the adapter for the same ensemble does not retrace."""

    def __init__(self, dynamics_fn, reward_fn, termination_fn, model, propagation):
        object.__setattr__(self, "dynamics_fn", dynamics_fn)
        object.__setattr__(self, "reward_fn", reward_fn)
        object.__setattr__(self, "termination_fn", termination_fn)
        object.__setattr__(self, "_key", (model, propagation, reward_fn, termination_fn))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _EnsembleModel) and self._key == other._key
