"""Shared tiny configurations: every test runs in seconds on a 2-core CPU."""

import dataclasses

import pytest

from mbpo_jax.config import MBPOConfig, preset
from mbpo_jax.dynamics import EnsembleConfig
from mbpo_jax.sac import SACConfig


def tiny_mbpo(**changes) -> MBPOConfig:
    """MBPO on the pure-JAX point mass, small enough to compile and run an epoch in seconds."""
    base = dataclasses.replace(
        preset("point_mass"),
        steps_per_epoch=40,
        init_exploration_steps=40,
        model_train_freq=20,
        rollout_batch_size=32,
        num_sac_updates=2,
        total_steps=200,
        eval_episodes=4,
        rollout_schedule=(0, 2, 1, 3),
        ensemble=EnsembleConfig(
            num_members=3,
            num_elites=2,
            hidden_sizes=(16, 16),
            max_epochs=5,
            batch_size=32,
            weight_decays=None,
        ),
        sac=SACConfig(hidden_sizes=(16, 16), batch_size=20),
    )
    return dataclasses.replace(base, **changes).validate()


@pytest.fixture
def tiny_config() -> MBPOConfig:
    return tiny_mbpo()
