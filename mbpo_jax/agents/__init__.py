"""Agents built from the project's components (model-free SAC; MBPO lives in `mbpo_jax.mbpo`)."""

from mbpo_jax.agents.sac_agent import SACAgent, SACAgentConfig, SACAgentState

__all__ = ["SACAgent", "SACAgentConfig", "SACAgentState"]
