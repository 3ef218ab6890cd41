"""Orbax checkpoints of a whole train state (all seeds, buffers, optimisers, keys).

A checkpoint directory holds `config.json` next to orbax's numbered step folders, so that a
resumed run can check it continues the same experiment.
"""

from __future__ import annotations

import inspect
import json
import os
from collections.abc import Callable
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


def _pick_step(mngr: ocp.CheckpointManager, directory: str, step: int | None) -> int:
    steps = sorted(mngr.all_steps())
    if not steps:
        raise CheckpointError(f"no complete checkpoint in {directory!r}")
    if step is None:
        return steps[-1]
    if step not in steps:
        raise CheckpointError(f"no checkpoint {step} in {directory!r}; it holds {steps}")
    return step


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
        step = _pick_step(mngr, directory, step)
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


def _reads_parts() -> bool:
    # `partial_restore` came to orbax's PyTree reads after 0.11.0, the oldest this project
    # allows; without it the whole state is read and the part taken from it
    return "partial_restore" in inspect.signature(ocp.args.PyTreeRestore).parameters


def restore_part(
    directory: str, target: Any, part: Callable[[Any], Any], step: int | None = None
) -> tuple[int, Any]:
    """Restores only `part(state)` of checkpoint `step`, reading nothing else from disk.

    An evaluation needs a run's policy parameters (kilobytes), not its replay buffers
    (gigabytes at Hopper's capacities). The checkpoint is still checked against the whole of
    `target`: every stored array must have the template's shape and dtype, as in `restore`,
    so a checkpoint of another configuration is refused, not read into the wrong leaves.

    Args:
        directory: checkpoint directory.
        target: the whole state's structure, e.g. its `jax.eval_shape`.
        part: selects the subtree to read, e.g. `lambda s: s.seeds.sac.policy_params`.
        step: which checkpoint; None for the newest.

    Returns:
        (step, the restored subtree, shaped as `part(target)`).

    Raises:
        CheckpointError: no checkpoint, or one that does not match `target`.
    """
    if not _reads_parts():
        step, state = restore(directory, target, step)
        return step, part(state)
    if not os.path.isdir(directory):
        raise CheckpointError(f"checkpoint directory {directory!r} does not exist")
    leaves, treedef = jax.tree.flatten(target)
    # the positions of the part's leaves in the whole state's flat list, which keys the payload
    positions, part_def = jax.tree.flatten(part(jax.tree.unflatten(treedef, range(len(leaves)))))
    wanted = {k: ocp.utils.to_shape_dtype_struct(x) for k, x in _payload(leaves).items()}
    handler = ocp.PyTreeCheckpointHandler()
    with ocp.CheckpointManager(os.path.abspath(directory), item_handlers=handler) as mngr:
        step = _pick_step(mngr, directory, step)
        where = f"checkpoint {step} in {directory!r}"
        try:
            meta = mngr.item_metadata(step)
            stored = dict(getattr(meta, "tree", meta))
        except Exception as e:
            raise CheckpointError(f"{where} is corrupt: {type(e).__name__}: {e}") from e
        if set(stored) != set(wanted):
            raise CheckpointError(
                f"{where} does not match this configuration: {len(stored)} arrays stored, "
                f"{len(wanted)} expected"
            )
        for key, want in wanted.items():
            got = (tuple(stored[key].shape), stored[key].dtype)
            if got != (want.shape, want.dtype):
                raise CheckpointError(
                    f"{where} does not match this configuration: array {key} is "
                    f"{got[1]}{list(got[0])}, expected {want.dtype}{list(want.shape)}"
                )
        keys = [f"{i:05d}" for i in positions if leaves[i].size > 0]
        abstract = {k: wanted[k] for k in keys}
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        restore_args = {
            k: ocp.ArrayRestoreArgs(dtype=a.dtype, shape=a.shape, sharding=device)
            for k, a in abstract.items()
        }
        args = ocp.args.PyTreeRestore(abstract, restore_args=restore_args, partial_restore=True)
        try:
            got = mngr.restore(step, args=args) if keys else {}
        except Exception as e:
            raise CheckpointError(f"{where} is corrupt: {type(e).__name__}: {e}") from e
    restored = [
        got[f"{i:05d}"] if leaves[i].size > 0 else jnp.zeros(leaves[i].shape, leaves[i].dtype)
        for i in positions
    ]
    return int(step), jax.tree.unflatten(part_def, restored)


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
