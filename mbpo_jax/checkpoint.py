"""Orbax checkpoints of a whole train state (all seeds, buffers, optimisers, keys).

A checkpoint directory holds `config.json` next to orbax's numbered step folders, so that a
resumed run can check it continues the same experiment.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupt or belongs to another configuration."""


def _manager(directory: str, max_to_keep: int | None = 3) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def _payload(leaves: list[Any]) -> dict[str, Any]:
    # Orbax cannot store zero-size arrays (MJX data has some, e.g. no actuator activations);
    # they carry no information, so only the non-empty leaves are written, keyed by position.
    return {f"{i:05d}": x for i, x in enumerate(leaves) if x.size > 0}


def save(directory: str, step: int, state: Any, max_to_keep: int | None = 3) -> None:
    """Writes `state` as checkpoint `step` under `directory` (blocking until it is on disk).

    Older checkpoints beyond `max_to_keep` are removed by orbax only after the new one is
    complete, so a crash mid-save never loses the last good checkpoint.
    """
    with _manager(directory, max_to_keep) as mngr:
        mngr.save(step, args=ocp.args.StandardSave(_payload(jax.tree.leaves(state))))
        mngr.wait_until_finished()


def latest_step(directory: str) -> int | None:
    """The newest complete checkpoint step in `directory`, or None if there is none."""
    if not os.path.isdir(directory):
        return None
    with _manager(directory) as mngr:
        return mngr.latest_step()


def restore(directory: str, target: Any, step: int | None = None) -> tuple[int, Any]:
    """Restores checkpoint `step` (default: the newest) with the structure of `target`.

    Args:
        directory: checkpoint directory.
        target: a state of the same structure, or its `jax.eval_shape` (which needs no
            compiled init); only shapes, dtypes and the tree structure are used.
        step: which checkpoint; None for the newest.

    Returns:
        (step, restored state).

    Raises:
        CheckpointError: no checkpoint, or one that cannot be read into `target`.
    """
    if not os.path.isdir(directory):
        raise CheckpointError(f"checkpoint directory {directory!r} does not exist")
    with _manager(directory) as mngr:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {directory!r}")
        leaves, treedef = jax.tree.flatten(target)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _payload(leaves))
        try:
            stored = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises many types for a damaged or mismatched tree
            raise CheckpointError(
                f"checkpoint {step} in {directory!r} is corrupt or does not match this "
                f"configuration: {type(e).__name__}: {e}"
            ) from e
    # the zero-size leaves were not written (`_payload`): they are made empty here (built only
    # for those, since a default argument would allocate every leaf's size once more)
    restored = [
        stored[f"{i:05d}"] if f"{i:05d}" in stored else jnp.zeros(x.shape, x.dtype)
        for i, x in enumerate(leaves)
    ]
    return int(step), jax.tree.unflatten(treedef, restored)


def write_config(directory: str, config_dict: dict[str, Any]) -> None:
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "config.json"), "w") as f:
        json.dump(config_dict, f, indent=2, sort_keys=True)


def read_config(directory: str) -> dict[str, Any]:
    path = os.path.join(directory, "config.json")
    if not os.path.exists(path):
        raise CheckpointError(f"{path} not found: is {directory!r} a run directory?")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from e
